name: default
description: >
  Every shipped closed-loop scenario (SUMO: synthetic networks and two real networks shipped
  with SUMO, which are evaluation-only for the perception models; plus the highway-env
  backend), each with seeded hazards; ten seeds each.
scenarios:
  - urban_grid
  - highway
  - cut_in
  - onramp_merge
  - unprotected_turn
  - stopped_vehicle
  - curve_stopped
  - stop_and_go
  - braunschweig_fokr
  - a10_motorway
  - highway-env:highway
  - highway-env:merge
  - highway-env:roundabout
  - highway-env:intersection
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
