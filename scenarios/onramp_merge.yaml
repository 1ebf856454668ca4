name: onramp_merge
description: The ego merges from an on-ramp into two-lane motorway traffic over a 300 m acceleration lane.
network:
  plain: {nodes: nets/onramp.nod.xml, edges: nets/onramp.edg.xml, connections: nets/onramp.con.xml}
  options: {default.lanewidth: 3.75}
demand:
  period_s: null
  initial_vehicles: 10
  vehicle_mix: {car: 0.85, truck: 0.15}
  flows:
    - {from: M0M1, to: M2M3, vehs_per_hour: 2400}
    - {from: M3M2, to: M1M0, vehs_per_hour: 1200}
    - {from: R0M1, to: M2M3, vehs_per_hour: 300}
ego:
  route: [R0M1, M1M2, M2M3]
  depart_pos_m: 30
  depart_speed_mps: 18
duration_s: 50
seed: 0
