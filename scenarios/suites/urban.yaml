name: urban
description: Signalised and priority urban scenarios (traffic lights, crossings, unprotected turns).
scenarios:
  - urban_grid
  - unprotected_turn
  - braunschweig_fokr
seeds: [0, 1, 2, 3, 4]
