name: highway
description: Dual three-lane motorway; a lead vehicle spawned 35-50 m ahead at motorway speed brakes hard to a stop.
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
  depart_speed_mps: 21
  route_length_m: 700
duration_s: 70
seed: 0
# Per seed: the gap, the braking time, its strength and how long the lead stands are drawn.
events:
  - {kind: spawn_lead, at_s: 1.0, gap_m: [35, 50], speed_mps: [20, 24]}
  - {kind: lead_brake, at_s: [8, 16], decel_mps2: [6, 9], to_speed_mps: 0.0, hold_s: [2, 5]}
