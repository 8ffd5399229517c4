"""Reader for the dVRK's arm and tool configuration files (JSON with ``//`` and ``/* */`` comments).

Keys read (as in the dVRK's ``share/kinematic`` and ``share/tool`` files):

- ``DH.convention`` (must be ``"modified"``) and ``DH.joints`` (older files: ``DH.links``), each joint
  with ``name, type, alpha, A, theta, D, offset, qmin, qmax``;
- tools only: ``jaw.qmin / jaw.qmax`` and the 4x4 ``tooltip_offset``.

Every problem raises :class:`surgcalib.errors.ConfigError` naming the file and what is wrong; a JSON
syntax error gives the line and column in the original file (comments are blanked, not removed, so the
positions stay true).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from surgcalib.errors import ConfigError
from surgcalib.kinematics.dh import DHChain, DHJoint

_JOINT_KEYS = ("alpha", "A", "theta", "D")


def strip_json_comments(text: str, source: str = "<string>") -> str:
    """Blank out ``//`` and ``/* */`` comments outside strings, keeping every newline and column.

    Args:
        text: JSON text with comments.
        source: name used in error messages.

    Raises:
        ConfigError: for a ``/*`` comment that is never closed.
    """
    out = list(text)
    i, n = 0, len(text)
    in_string = False
    while i < n:
        c = text[i]
        if in_string:
            if c == "\\":
                i += 2
                continue
            if c == '"':
                in_string = False
            i += 1
        elif c == '"':
            in_string = True
            i += 1
        elif text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            out[i:j] = " " * (j - i)
            i = j
        elif text.startswith("/*", i):
            j = text.find("*/", i + 2)
            if j < 0:
                line = text.count("\n", 0, i) + 1
                col = i - (text.rfind("\n", 0, i) + 1) + 1
                raise ConfigError(f"{source}: '/*' comment opened at line {line} col {col} is never closed")
            for k in range(i, j + 2):
                if out[k] != "\n":
                    out[k] = " "
            i = j + 2
        else:
            i += 1
    return "".join(out)


def read_dvrk_json(path: str | Path) -> dict[str, Any]:
    """Parse a dVRK JSON file (comments allowed) into a dict.

    Raises:
        ConfigError: missing/unreadable file, syntax error (with line and column), or a non-object top.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"{path}: cannot read dVRK config ({e.strerror or e})") from e
    return _parse(text, str(path))


def _parse(text: str, source: str) -> dict[str, Any]:
    try:
        data = json.loads(strip_json_comments(text, source))
    except json.JSONDecodeError as e:
        raise ConfigError(f"{source}: invalid JSON at line {e.lineno} col {e.colno}: {e.msg}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def _number(value: Any, source: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{source}: {where} must be a finite number, got {value!r}")
    return float(value)


def dh_chain_from_config(cfg: dict[str, Any], source: str = "<config>") -> DHChain:
    """Build the :class:`DHChain` of a parsed dVRK arm or tool config (``cfg["DH"]``)."""
    dh = cfg.get("DH")
    if not isinstance(dh, dict):
        raise ConfigError(f"{source}: missing object 'DH' (the kinematic chain)")
    convention = dh.get("convention", "modified")
    if convention != "modified":
        raise ConfigError(f"{source}: DH.convention must be 'modified', got {convention!r}")
    key = "joints" if "joints" in dh else "links"
    links = dh.get(key)
    if not isinstance(links, list) or not links:
        raise ConfigError(f"{source}: DH.joints must be a non-empty list of joints")
    joints = []
    for i, link in enumerate(links):
        where = f"DH.{key}[{i}]"
        if not isinstance(link, dict):
            raise ConfigError(f"{source}: {where} must be an object, got {type(link).__name__}")
        name = link.get("name", f"joint{i + 1}")
        where = f"DH.{key}[{i}] ({name})"
        jtype = link.get("type")
        if jtype not in ("revolute", "prismatic"):
            raise ConfigError(f"{source}: {where}.type must be 'revolute' or 'prismatic', got {jtype!r}")
        vals = {}
        for k in _JOINT_KEYS:
            if k not in link:
                raise ConfigError(f"{source}: {where} is missing key {k!r}")
            vals[k] = _number(link[k], source, f"{where}.{k}")
        offset = _number(link.get("offset", 0.0), source, f"{where}.offset")
        qmin = _number(link["qmin"], source, f"{where}.qmin") if "qmin" in link else -math.inf
        qmax = _number(link["qmax"], source, f"{where}.qmax") if "qmax" in link else math.inf
        if qmin > qmax:
            raise ConfigError(f"{source}: {where}: qmin ({qmin}) > qmax ({qmax})")
        joints.append(DHJoint(name, jtype, offset=offset, qmin=qmin, qmax=qmax, **vals))
    return DHChain(joints)


@dataclass(frozen=True)
class ToolConfig:
    """What a dVRK tool file says about the instrument's kinematics.

    Attributes:
        chain: the tool's DH joints (for a PSM tool: roll, wrist pitch, wrist yaw).
        tooltip_offset: ``[4, 4]`` float64, ``T_dh_tip`` (last DH frame to the tool-tip frame).
        jaw_qmin: lower jaw-opening limit (rad), ``-inf`` when the file has none.
        jaw_qmax: upper jaw-opening limit (rad), ``+inf`` when the file has none.
        source: the file the values came from.
    """

    chain: DHChain
    tooltip_offset: torch.Tensor
    jaw_qmin: float
    jaw_qmax: float
    source: str


def tool_from_config(cfg: dict[str, Any], source: str = "<config>") -> ToolConfig:
    """Read the DH chain, ``tooltip_offset`` and ``jaw`` limits of a parsed dVRK tool config."""
    chain = dh_chain_from_config(cfg, source)
    raw = cfg.get("tooltip_offset")
    if raw is None:
        T = torch.eye(4, dtype=torch.float64)
    else:
        try:
            T = torch.tensor(raw, dtype=torch.float64)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{source}: tooltip_offset must be a 4x4 list of numbers ({e})") from e
        if T.shape != (4, 4) or not bool(torch.isfinite(T).all()):
            raise ConfigError(f"{source}: tooltip_offset must be a finite 4x4 matrix, got shape {tuple(T.shape)}")
        R = T[:3, :3]
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
        if (
            not torch.allclose(R.T @ R, torch.eye(3, dtype=torch.float64), atol=1e-6)
            or abs(float(torch.linalg.det(R)) - 1.0) > 1e-6
            or not torch.allclose(T[3], bottom)
        ):
            raise ConfigError(f"{source}: tooltip_offset must be a rigid transform (rotation + translation)")
    jaw = cfg.get("jaw", {})
    if not isinstance(jaw, dict):
        raise ConfigError(f"{source}: 'jaw' must be an object with qmin/qmax")
    jmin = _number(jaw["qmin"], source, "jaw.qmin") if "qmin" in jaw else -math.inf
    jmax = _number(jaw["qmax"], source, "jaw.qmax") if "qmax" in jaw else math.inf
    return ToolConfig(chain, T, jmin, jmax, source)


def load_dh_chain(path: str | Path) -> DHChain:
    """Read the DH chain of a dVRK arm (``PSM.json``, ``ECM.json``, ...) or tool file."""
    return dh_chain_from_config(read_dvrk_json(path), str(path))


def load_tool(path: str | Path) -> ToolConfig:
    """Read a dVRK tool file (``LARGE_NEEDLE_DRIVER_400006.json``, ...)."""
    return tool_from_config(read_dvrk_json(path), str(path))


def builtin_config(name: str) -> dict[str, Any]:
    """Parse one of the dVRK configs shipped in ``surgcalib/kinematics/configs`` (e.g. ``"PSM.json"``)."""
    res = resources.files("surgcalib.kinematics") / "configs" / name
    if not res.is_file():
        available = sorted(p.name for p in (resources.files("surgcalib.kinematics") / "configs").iterdir())
        raise ConfigError(f"no built-in dVRK config {name!r}; available: {available}")
    return _parse(res.read_text(encoding="utf-8"), f"surgcalib/kinematics/configs/{name}")
