"""Policies, losses and the learner step (PyTorch). Imports `bodies`, never `service`."""
