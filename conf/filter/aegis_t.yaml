# AEGIS, translational: u = [u_v, u_z] in R^6; rotation zeroed while the layer intervenes.
# Everything else is aegis's (docs/design.md section 5); a new filter inherits it the same way.
defaults:
  - aegis
  - _self_

name: aegis_t
cbf:
  mode: translational
