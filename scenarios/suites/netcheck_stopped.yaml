name: netcheck_stopped
description: >
  The netcheck pair on the one hazard where the surrogate fits disagreed: the shipped tiny network
  and its clean measured profile on stopped_vehicle, 10 seeds, 30 s, both at 2 Hz keyframe
  perception (netcheck.yaml's cells). About 10 minutes on one core. Pass --profiles F to drive
  another fit of the same network's records (docs/perception.md, "Cars found, not cells").
scenarios:
  - stopped_vehicle
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
duration_s: 30
iou_every: 5
cells:
  - {name: net-tiny-clean, perception: network, model: tiny, perception_every: 5}
  - {name: sur-tiny-clean, perception: surrogate, profile: "measured:tiny:clean", perception_every: 5}
