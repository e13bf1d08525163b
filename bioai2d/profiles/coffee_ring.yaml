# A drop-cast film (Supp. Fig. 15a): the coffee-ring effect leaves the rim thicker,
# and Marangoni flow leaves the interior uneven. Everything else is the default pad.
version: 1
name: coffee_ring
description: default pad with a drop-cast film (thick rim, uneven interior)
film:
  nonuniformity:
    model: edge
    edge_thickness: 3.0   # the rim is 3x as thick as the centre ...
    edge_width: 8.0       # ... falling off over ~8 mm
    marangoni: 0.25       # log-thickness std of the uneven interior
    correlation: 20.0     # mm
    seed: 1
