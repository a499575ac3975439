# AEGIS, translational: u = [u_v, sigma]; the nominal rotation is applied and certified (rotation: keep),
# or zeroed as in the authors' code (filter.cbf.rotation=zero, the paper's column).
# Everything else is aegis's (docs/design.md); a new filter inherits it the same way.
defaults:
  - aegis
  - _self_

name: aegis_t
cbf:
  mode: translational
