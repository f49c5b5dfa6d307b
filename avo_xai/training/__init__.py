"""Training: the paper's se(3) loss, random sub-sequence sampling and the training loop."""
