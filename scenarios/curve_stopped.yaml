name: curve_stopped
description: Rural two-lane road; a vehicle stands in the ego's lane just past a 90 degree bend, so it appears late; oncoming traffic passes close.
network:
  plain: {nodes: nets/rural.nod.xml, edges: nets/rural.edg.xml}
  options: {default.lanewidth: 3.5}
demand:
  period_s: null
  initial_vehicles: 0
  vehicle_mix: {car: 0.85, van: 0.1, truck: 0.05}
  flows:
    - {from: DC, to: BA, vehs_per_hour: 400}
ego:
  route: [AB, BC, CD]
  depart_pos_m: 100
  depart_speed_mps: 15
  route_length_m: 550
duration_s: 75
seed: 0
events:
  # just past the bend: visible only from inside it
  - {kind: stopped_vehicle, at_s: 0.0, edge: CD, lane: 0, pos_m: [5, 35], type: [car, van, truck], hold_s: [2, 5], release_gap_m: 30}
