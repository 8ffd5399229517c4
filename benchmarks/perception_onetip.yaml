# Experiment: the tip refiner also trained on windows centred on one tip (30% of them), as at test time
# when the main network merges the two tips. Default config otherwise; run with --resume on a copy of a
# finished default run's MODEL.ckpt, so that only the refiner stage trains.
threads: 1
tip_refiner: {one_tip_share: 0.3}
