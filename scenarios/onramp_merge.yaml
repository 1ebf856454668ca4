name: onramp_merge
description: The ego merges from an on-ramp into two-lane motorway traffic; a motorway vehicle timed per seed reaches the lane drop together with it.
network:
  plain: {nodes: nets/onramp.nod.xml, edges: nets/onramp.edg.xml, connections: nets/onramp.con.xml}
  options: {default.lanewidth: 3.75}
demand:
  period_s: null
  initial_vehicles: 10
  vehicle_mix: {car: 0.85, truck: 0.15}
  flows:
    - {from: M0M1, to: M2M3, vehs_per_hour: 1800}
    - {from: M3M2, to: M1M0, vehs_per_hour: 1200}
    - {from: R0M1, to: M2M3, vehs_per_hour: 300}
ego:
  route: [R0M1, M1M2, M2M3]
  depart_pos_m: 30
  depart_speed_mps: 18
  route_length_m: 800
duration_s: 75
seed: 0
events:
  # motorway traffic in the lane that merges with the ego's acceleration lane at the lane drop
  - {kind: spawn_vehicle, at_s: [14, 24], edge: M0M1, lane: 0, pos_m: [150, 450], speed_mps: [20, 26], to_edge: M2M3, type: [car, van, truck]}
