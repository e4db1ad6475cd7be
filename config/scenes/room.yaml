# The bundled default scene: a 6 × 5 × 2.6 m room around the rig.
# Sweep base frame (DESIGN.md): origin on the servo axis at the laser's height, x forward, y left, z up;
# the laser stands 0.4 m above the floor. Lengths in metres.
name: room
description: 6 x 5 x 2.6 m room with a table, a chair, a pillar, a ball and a box hanging from the ceiling
solids:
  - {type: room, name: walls, min: [-2.2, -2.3, -0.4], max: [3.8, 2.7, 2.2]}
  # Table, 1.2 x 0.8 m, 0.75 m high.
  - {type: box, name: table_top, min: [1.6, -1.8, 0.31], max: [2.8, -1.0, 0.35]}
  - {type: box, name: table_leg_1, min: [1.65, -1.75, -0.4], max: [1.70, -1.70, 0.31]}
  - {type: box, name: table_leg_2, min: [2.70, -1.75, -0.4], max: [2.75, -1.70, 0.31]}
  - {type: box, name: table_leg_3, min: [1.65, -1.10, -0.4], max: [1.70, -1.05, 0.31]}
  - {type: box, name: table_leg_4, min: [2.70, -1.10, -0.4], max: [2.75, -1.05, 0.31]}
  # Chair: seat 0.45 m above the floor on four thin round legs, with a backrest.
  - {type: box, name: chair_seat, min: [1.8, 1.2, 0.03], max: [2.25, 1.65, 0.06]}
  - {type: cylinder, name: chair_leg_1, center: [1.83, 1.23], radius: 0.015, z: [-0.4, 0.03]}
  - {type: cylinder, name: chair_leg_2, center: [2.22, 1.23], radius: 0.015, z: [-0.4, 0.03]}
  - {type: cylinder, name: chair_leg_3, center: [1.83, 1.62], radius: 0.015, z: [-0.4, 0.03]}
  - {type: cylinder, name: chair_leg_4, center: [2.22, 1.62], radius: 0.015, z: [-0.4, 0.03]}
  - {type: box, name: chair_back, min: [2.22, 1.2, 0.06], max: [2.25, 1.65, 0.5]}
  # A box hanging from the ceiling on a cord.
  - {type: box, name: hanging_box, min: [-1.2, 1.0, 1.5], max: [-0.8, 1.4, 1.8]}
  - {type: cylinder, name: cord, center: [-1.0, 1.2], radius: 0.004, z: [1.8, 2.2]}
  # A pillar in a corner and a ball on the floor.
  - {type: cylinder, name: pillar, center: [-1.5, -1.6], radius: 0.15, z: [-0.4, 2.2]}
  - {type: sphere, name: ball, center: [1.0, -0.5, -0.25], radius: 0.15}
