"""LLGD's training side: data, networks, losses, the trainer and evaluation (torch)."""
