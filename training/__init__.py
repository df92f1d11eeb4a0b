"""The builtin priors' training: recipes, rendered data, the judge of samples, shipping.

Not part of the installed package: it runs from a checkout of the repository
(``python -m training {pixel,vae,latent}``, ``python -m training.ship``) and writes the weights
that m3d.priors.builtin ships.
"""
