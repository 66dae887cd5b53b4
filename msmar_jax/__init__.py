"""MSMAR-RL learners, discriminator, recovery policy, training and evaluation."""
