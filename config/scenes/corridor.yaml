# A 30 m corridor, 2.2 m wide: along it the walls are beyond the LD19's 12 m, so those beams get no return.
# Sweep base frame (DESIGN.md): x forward, y left, z up, the laser 0.4 m above the floor. Metres.
name: corridor
description: 30 x 2.2 x 2.6 m corridor with a cabinet, a bin and a pillar
solids:
  - {type: room, name: walls, min: [-15.0, -1.0, -0.4], max: [15.0, 1.2, 2.2]}
  - {type: box, name: cabinet, min: [3.0, 0.8, -0.4], max: [3.6, 1.2, 1.4]}
  - {type: cylinder, name: bin, center: [-2.0, -0.75], radius: 0.2, z: [-0.4, 0.2]}
  - {type: cylinder, name: pillar, center: [6.0, -0.8], radius: 0.18, z: [-0.4, 2.2]}
