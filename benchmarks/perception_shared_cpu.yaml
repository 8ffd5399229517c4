# Reduced run for a heavily shared 2-core CPU (used for benchmarks/results/perception.md on 2026-12-13,
# when this process got ~15% of one core): 3 epochs over <= 120 evenly spread frames per video, 1 torch
# thread (2 threads under contention burned ~3x the CPU time per step spinning). Architecture, input
# size, batch, learning rate and augmentation are the defaults.
epochs: 3
max_frames_per_video: 120
threads: 1
