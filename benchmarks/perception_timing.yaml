# Timing only: one epoch of each stage with 2 torch threads, to measure the step times of the default
# architecture on an otherwise idle 2-core machine (the schedule differs from the default run, the cost
# of a step does not). `surgcalib train-perception ROOT --videos 0-6 --out OUT.pt --config <this file>`,
# then read train_info (history, tip_refiner_history) of OUT.pt.
epochs: 1
threads: 2
tip_refiner: {epochs: 1}
