"""Outputs: particle frames (PLY, ``.npz``), renders, surfaces, TensorBoard, checkpoints."""
