# Built-in scenes: Meta-World objects on one table around the Sawyer arm.
#
# Positions are those of each object's Meta-World body in world coordinates (metres; the
# arm's base is at the origin, the table spans x -0.7..0.7, y 0.2..1.0). `jitter` is the
# half-width of the uniform draw around `pos` in every episode. `state` is the state an
# object starts a command in (see `legion compose --list-scenes`). `goals` place the goals
# of subtasks whose goal is not fixed by an object (reach, push, pick-place, coffee-pull).
#
# A user file in the same format adds scenes: `legion compose --scenes FILE ...`.

table:
  description: >-
    Six objects around the arm: a window at the back, a drawer at the back right, a plug
    in its wall at the back left, a button box at the front left, a faucet in the middle
    and a puck in front.
  home: [0.0, 0.6, 0.2]
  objects:
    puck:      {pos: [-0.09, 0.45, 0.02], jitter: [0.02, 0.02, 0.0]}
    window:    {pos: [-0.02, 0.90, 0.20], jitter: [0.02, 0.01, 0.0], state: open}
    drawer:    {pos: [0.40, 0.88, 0.0], jitter: [0.01, 0.01, 0.0], state: closed}
    buttonbox: {pos: [-0.30, 0.50, 0.115], jitter: [0.02, 0.02, 0.0]}
    faucet:    {pos: [0.02, 0.62, 0.0], jitter: [0.01, 0.01, 0.0]}
    plug:      {pos: [-0.40, 0.78, 0.0], jitter: [0.02, 0.02, 0.0]}
  goals:
    push:       {pos: [-0.09, 0.65, 0.02], jitter: [0.02, 0.01, 0.0]}
    reach:      {pos: [-0.09, 0.66, 0.20], jitter: [0.02, 0.01, 0.02]}
    pick-place: {pos: [-0.09, 0.65, 0.15], jitter: [0.02, 0.01, 0.02]}

coffee:
  description: >-
    A coffee machine at the back and a mug in front of it, to the right.
  home: [0.0, 0.6, 0.2]
  objects:
    coffee-machine: {pos: [-0.02, 0.95, 0.0], jitter: [0.015, 0.005, 0.0]}
    mug:            {pos: [0.12, 0.57, 0.0], jitter: [0.015, 0.015, 0.0]}
  goals:
    coffee-pull: {pos: [0.07, 0.57, 0.0], jitter: [0.01, 0.01, 0.0]}
