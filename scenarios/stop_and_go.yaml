name: stop_and_go
description: >
  Dense motorway traffic before a merge and lane drop; the vehicle ahead of the ego repeatedly
  slows to a crawl or a stop (scripted jam waves) and a neighbour cuts in.
network:
  plain: {nodes: nets/onramp.nod.xml, edges: nets/onramp.edg.xml, connections: nets/onramp.con.xml}
  options: {default.lanewidth: 3.75}
demand:
  period_s: null
  initial_vehicles: 90
  sigma: 0.9
  vehicle_mix: {car: 0.85, van: 0.05, truck: 0.1}
  flows:
    - {from: M0M1, to: M2M3, vehs_per_hour: 3600}
    - {from: R0M1, to: M2M3, vehs_per_hour: 1000}
    - {from: M3M2, to: M1M0, vehs_per_hour: 1800}
ego:
  route: [M0M1, M1M2, M2M3]
  depart_pos_m: 100
  depart_speed_mps: 10
duration_s: 60
seed: 0
events:
  - {kind: spawn_lead, at_s: 0.5, gap_m: 20}
  - {kind: lead_brake, at_s: 5.0, decel_mps2: 4.0, to_speed_mps: 0.0, hold_s: 3.0}
  - {kind: cut_in, at_s: 12.0, gap_m: 10, side: left, speed_delta_mps: -2.0, duration_s: 2.0}
  - {kind: lead_brake, at_s: 18.0, decel_mps2: 4.0, to_speed_mps: 2.0, hold_s: 4.0}
  - {kind: lead_brake, at_s: 30.0, decel_mps2: 5.0, to_speed_mps: 0.0, hold_s: 4.0}
  - {kind: lead_brake, at_s: 44.0, decel_mps2: 4.0, to_speed_mps: 1.0, hold_s: 3.0}
