# Issue 5 experiment: the jaw-tip channels weighted 3x in the heatmap and offset losses, 6 epochs (compare with the 6-epoch default run).
epochs: 6
tip_weight: 3.0
