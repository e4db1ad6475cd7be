# Nothing but floor, walls and ceiling: six planes, handy for calibrating lag and mount offsets.
# Sweep base frame (DESIGN.md): x forward, y left, z up, the laser 0.4 m above the floor. Metres.
name: empty_room
description: empty 5 x 4 x 2.5 m room
solids:
  - {type: room, name: walls, min: [-2.0, -1.8, -0.4], max: [3.0, 2.2, 2.1]}
