"""Modified-DH chains: against an explicit product of elementary transforms, batching, gradients, checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from surgcalib.errors import ShapeError, SurgcalibError
from surgcalib.kinematics import PSM, DHChain, DHJoint


def _rot(axis, angle):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler(axis, angle).as_matrix()
    return T


def _trans(axis, d):
    T = np.eye(4)
    T["xyz".index(axis), 3] = d
    return T


def _reference_chain(joints, q):
    """Rx(alpha) Tx(A) Rz(theta) Tz(D), multiplied out with numpy and scipy."""
    T, out = np.eye(4), [np.eye(4)]
    for j, qi in zip(joints, q):
        theta = j.theta + (j.offset + qi if j.type == "revolute" else 0.0)
        D = j.D + (j.offset + qi if j.type == "prismatic" else 0.0)
        T = T @ _rot("x", j.alpha) @ _trans("x", j.A) @ _rot("z", theta) @ _trans("z", D)
        out.append(T)
    return np.stack(out)


JOINTS = [
    DHJoint("a", "revolute", alpha=0.3, A=0.02, theta=0.1, D=0.05, offset=0.2, qmin=-2, qmax=2),
    DHJoint("b", "prismatic", alpha=-1.1, A=-0.01, theta=0.4, D=0.03, offset=-0.1, qmin=0, qmax=0.3),
    DHJoint("c", "revolute", alpha=2.0, A=0.0, theta=-0.7, D=-0.02, offset=0.0),
]


def test_matches_explicit_product():
    chain = DHChain(JOINTS)
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.uniform(-1, 1, 3)
        np.testing.assert_allclose(chain.forward(torch.tensor(q)).numpy(), _reference_chain(JOINTS, q), atol=1e-14)


def test_psm_chain_matches_explicit_product():
    psm = PSM.classic_lnd()
    q = np.array([0.3, -0.4, 0.15, 1.0, -0.5, 0.7])
    np.testing.assert_allclose(psm.forward(torch.tensor(q)).frames.numpy(), _reference_chain(psm.chain.joints, q), atol=1e-14)


def test_batched_shapes_dtype_and_consistency():
    chain = DHChain(JOINTS)
    q = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    F = chain.forward(q)
    assert F.shape == (2, 5, 4, 4, 4)
    torch.testing.assert_close(F[1, 3], chain.forward(q[1, 3]), rtol=0, atol=1e-15)
    F32 = chain.forward(q.float())
    assert F32.dtype == torch.float32
    torch.testing.assert_close(F32, F.float(), rtol=0, atol=1e-6)
    assert chain.forward([0.0, 0.1, 0.2]).dtype == torch.float64  # lists are accepted
    base = torch.eye(4, dtype=torch.float64)
    base[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    torch.testing.assert_close(chain.forward(q, base=base), base @ F)


def test_gradcheck_chain():
    chain = DHChain(JOINTS)
    q = torch.tensor([[0.3, 0.1, -0.4], [1.0, 0.2, 0.5]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: chain.forward(x), (q,), eps=1e-6, atol=1e-8)


def test_gradcheck_psm_forward():
    psm = PSM.classic_lnd()
    q = torch.tensor([[0.2, -0.3, 0.12, 0.8, 0.4, -0.6], [-0.5, 0.1, 0.18, -2.0, -0.9, 0.3]],
                     dtype=torch.float64, requires_grad=True)
    jaw = torch.tensor([0.4, 0.9], dtype=torch.float64, requires_grad=True)

    def f(q, jaw):
        p = psm.forward(q, jaw)
        return p.T_rcm_tip, p.keypoints, p.parts

    assert torch.autograd.gradcheck(f, (q, jaw), eps=1e-6, atol=1e-8)


def test_limits():
    psm = PSM.classic_lnd()
    q = torch.tensor([[0.0, 0.0, 0.1, 0.0, 0.0, 0.0], [0.0, 0.0, 0.3, 0.0, 0.0, 0.0]], dtype=torch.float64)
    ok = psm.chain.within_limits(q)
    assert ok[0].all() and not ok[1, 2] and ok[1, [0, 1, 3, 4, 5]].all()
    psm.forward(q)  # no check by default
    with pytest.raises(SurgcalibError, match=r"joint 3 \(insertion\) outside its limits \[0\.0, 0\.24\]: got values in \[0\.1, 0\.3\]"):
        psm.forward(q, check_limits=True)
    psm.forward(q[:1], check_limits=True)
    with pytest.raises(SurgcalibError, match=r"jaw outside its limits \[-0\.698132, 1\.39626\]"):
        psm.forward(q[:1], torch.tensor([1.5]), check_limits=True)
    psm.forward(q[:1], torch.tensor([-0.5]), check_limits=True)  # a squeeze within the tool's range


@pytest.mark.parametrize("shape", [(5,), (7,), (2, 5), ()])
def test_wrong_q_shape(shape):
    with pytest.raises(ShapeError, match=r"expected shape \[\.\.\., 6\] for joints \('yaw', 'pitch', 'insertion', 'roll', 'wrist_pitch', 'wrist_yaw'\), got"):
        PSM.classic_lnd().forward(torch.zeros(shape))


def test_nan_and_bad_jaw():
    psm = PSM.classic_lnd()
    q = torch.zeros(3, 6, dtype=torch.float64)
    with pytest.raises(SurgcalibError, match=r"joint values must be finite"):
        psm.forward(torch.tensor([0.0, float("nan"), 0.1, 0, 0, 0]))
    with pytest.raises(ShapeError, match=r"jaw: expected shape \(3,\) .*got \(3, 1\)"):
        psm.forward(q, torch.zeros(3, 1))
    with pytest.raises(ShapeError, match=r"jaw: expected shape \(3,\)"):
        psm.forward(q, torch.zeros(4))
    with pytest.raises(SurgcalibError, match=r"jaw: values must be finite"):
        psm.forward(q, torch.tensor([0.1, float("inf"), 0.0]))
    assert psm.forward(q, 0.3).jaw.shape == (3,)  # a scalar jaw broadcasts


def test_joint_validation():
    with pytest.raises(SurgcalibError, match=r"type must be 'revolute' or 'prismatic'"):
        DHJoint("x", "ball", 0, 0, 0, 0)
    with pytest.raises(SurgcalibError, match=r"at least one joint"):
        DHChain([])
