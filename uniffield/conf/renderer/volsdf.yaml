# VolSDF volume rendering of the learned field: Laplace-CDF density of the TSDF with a learnable
# beta; colour, features, depth and log-variances composited along rays
# (uniffield.rendering.volsdf.VolSDFRenderer).
name: volsdf
beta_init: 0.1        # initial Laplace scale beta, metres (learnable)
beta_min: 0.0001      # lower bound of beta, metres
learn_beta: true
n_stratified: 64      # stratified samples per ray over [near, far]
n_surface: 32         # samples per ray around the surface (input depth or TSDF zero crossing)
surface_sigma: 0.05   # std of the surface samples, metres
near: 0.05            # ray start, metres along the ray
far: 8.0              # ray end, metres
chunk: 4096           # rays per batch when rendering a full image
logvar_mode: logvar   # logvar: composite u (DESIGN.md); variance: log of composited exp(u)
normalize_depth: false
