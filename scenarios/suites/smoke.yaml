name: smoke
description: Two short motorway scenarios with scripted hazards, two seeds (CI and the Ray benchmark).
scenarios:
  - highway
  - stopped_vehicle
seeds: [0, 1]
