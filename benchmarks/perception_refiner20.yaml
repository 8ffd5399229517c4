# Experiment: the tip refiner trained 20 epochs instead of 12 (default config otherwise); run with
# --resume on a copy of a finished default run's MODEL.ckpt, so that only the refiner stage trains.
threads: 1
tip_refiner: {epochs: 20}
