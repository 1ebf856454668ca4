name: cut_in
description: Motorway; a neighbour cuts into the ego's lane at a short gap and brakes, later the new leader brakes hard.
network:
  plain: {nodes: nets/highway.nod.xml, edges: nets/highway.edg.xml}
  options: {default.lanewidth: 3.75}
demand:
  period_s: 2.0
  initial_vehicles: 30
  vehicle_mix: {car: 0.85, van: 0.05, truck: 0.1}
  flows:
    - {from: AB, to: BC, vehs_per_hour: 1200}
ego:
  route: [AB, BC]
  depart_pos_m: 30
  depart_speed_mps: 20
  depart_lane: "1"
  route_length_m: 650
duration_s: 60
seed: 0
events:
  - {kind: cut_in, at_s: [5, 12], gap_m: [8, 15], side: [left, right], speed_delta_mps: [-5, -2], duration_s: [1.5, 2.5]}
  - {kind: lead_brake, at_s: [18, 24], decel_mps2: [5, 8], to_speed_mps: [0, 5], hold_s: [2, 4], search_m: 60}
