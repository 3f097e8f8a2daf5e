"""PyTorch networks, losses and training (DATAP tracker, segmentation head, depth)."""
