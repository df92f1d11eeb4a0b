"""The procedural world that the builtin priors are trained on and evaluated against."""
