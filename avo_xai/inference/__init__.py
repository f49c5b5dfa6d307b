"""Forward-only inference over sequences (torch or onnxruntime) and trajectory integration."""
