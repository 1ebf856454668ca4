name: highway
description: Dual three-lane motorway; a spawned lead vehicle brakes hard in front of the ego.
network:
  plain: {nodes: nets/highway.nod.xml, edges: nets/highway.edg.xml}
  options: {default.lanewidth: 3.75}
demand:
  period_s: 1.5
  initial_vehicles: 40
  vehicle_mix: {car: 0.8, van: 0.05, truck: 0.12, motorcycle: 0.03}
  flows:
    - {from: AB, to: BC, vehs_per_hour: 1500}
    - {from: CB, to: BA, vehs_per_hour: 1500}
ego:
  route: [AB, BC]
  depart_pos_m: 20
  depart_speed_mps: 25
duration_s: 60
seed: 0
events:
  - {kind: spawn_lead, at_s: 1.0, gap_m: 35}
  - {kind: lead_brake, at_s: 12.0, decel_mps2: 8.0, to_speed_mps: 0.0, hold_s: 5.0}
