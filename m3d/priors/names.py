"""The names a stage config may choose among for its score distillation (no torch here: the
configs, and so `m3d --help`, import them)."""

WEIGHTINGS = ("uniform", "sigma2", "one-minus-alpha-bar")
"""SDS weightings w(t) (m3d.priors.schedule.NoiseSchedule.weight)."""
SCORES = ("sds", "ism")
"""Score distillations: SDS (m3d.priors.sds) and interval score matching (m3d.priors.ism)."""
