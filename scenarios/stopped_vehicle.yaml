name: stopped_vehicle
description: A broken-down car stands in the ego's motorway lane 120-220 m ahead; it is towed off once the ego has waited behind it.
network:
  plain: {nodes: nets/highway.nod.xml, edges: nets/highway.edg.xml}
  options: {default.lanewidth: 3.75}
demand:
  period_s: 2.0
  initial_vehicles: 25
  vehicle_mix: {car: 0.85, truck: 0.15}
ego:
  route: [AB, BC]
  depart_pos_m: 50
  depart_speed_mps: 20
  depart_lane: "1"
  route_length_m: 600
duration_s: 60
seed: 0
events:
  - {kind: stopped_vehicle, at_s: 0.0, ahead_of_ego_m: [120, 220], type: [car, van, truck], hold_s: [2, 5], release_gap_m: 30}
