name: default
description: Every shipped scenario, three seeds each (used by bevcar.suite).
scenarios:
  - urban_grid
  - highway
  - onramp_merge
  - unprotected_turn
  - stopped_vehicle
  - stop_and_go
  - braunschweig_fokr
seeds: [0, 1, 2]
