# Continuation of a default-config model (benchmarks/perception.py --init MODEL.pt): 3 more epochs over the
# same frames with a fresh warm-up + cosine at a third of the default peak rate. Used to see how far
# more training moves the accuracy (benchmarks/results/perception.md).
epochs: 3
lr: 0.001
warmup_steps: 20
threads: 1
