epochs: 2
batch_size: 4
frame_step: 2
