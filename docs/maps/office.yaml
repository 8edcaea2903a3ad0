# marl_crowd map: an office floor, 12 m square, two desks and a partition wall with gaps.
boundary: [[-6, -6], [6, -6], [6, 6], [-6, 6]]
obstacles:
  - [[-3, 1], [-1, 1], [-1, 2], [-3, 2]]
  - [[1, -2], [3, -2], [3, -1], [1, -1]]
walls:
  - [[0, -6], [0, -3]]
  - [[0, -1.5], [0, 1.5]]
  - [[0, 3], [0, 6]]
robot:
  start: [[-5.5, -5.5, -4, 5.5]]
  goal: [[4, -5.5, 5.5, 5.5]]
pedestrians: [[-5.5, -5.5, 5.5, 5.5]]
