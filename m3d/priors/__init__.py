"""Priors: the Prior protocol, score distillation, builtin priors, diffusers and ONNX backends."""
