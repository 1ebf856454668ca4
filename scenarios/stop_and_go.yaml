name: stop_and_go
description: >
  Dense motorway traffic before a merge and lane drop; the vehicle ahead of the ego repeatedly
  slows to a crawl or a stop (scripted jam waves, timed per seed) and a neighbour cuts in.
network:
  plain: {nodes: nets/onramp.nod.xml, edges: nets/onramp.edg.xml, connections: nets/onramp.con.xml}
  options: {default.lanewidth: 3.75}
demand:
  period_s: null
  initial_vehicles: 90
  sigma: 0.9
  vehicle_mix: {car: 0.85, van: 0.05, truck: 0.1}
  flows:
    - {from: M0M1, to: M2M3, vehs_per_hour: 3000}
    - {from: R0M1, to: M2M3, vehs_per_hour: 600}
    - {from: M3M2, to: M1M0, vehs_per_hour: 1800}
ego:
  route: [M0M1, M1M2, M2M3]
  depart_pos_m: 100
  depart_speed_mps: 10
  depart_lane: "1"
  route_length_m: 480
duration_s: 80
seed: 0
events:
  - {kind: spawn_lead, at_s: 0.5, gap_m: [15, 25]}
  - {kind: lead_brake, at_s: [4, 7], decel_mps2: [3, 5], to_speed_mps: 0.0, hold_s: [2, 4]}
  - {kind: cut_in, at_s: [11, 14], gap_m: [8, 12], side: right, speed_delta_mps: [-3, -1], duration_s: 2.0}
  - {kind: lead_brake, at_s: [18, 22], decel_mps2: [3, 5], to_speed_mps: [0, 3], hold_s: [2, 4]}
  - {kind: lead_brake, at_s: [30, 34], decel_mps2: [4, 6], to_speed_mps: 0.0, hold_s: [2, 4]}
