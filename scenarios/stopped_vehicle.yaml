name: stopped_vehicle
description: A broken-down car stands in the ego's lane 150 m ahead on the motorway.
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
  depart_speed_mps: 25
  depart_lane: "1"
duration_s: 40
seed: 0
events:
  - {kind: stopped_vehicle, at_s: 0.0, ahead_of_ego_m: 150, type: car}
