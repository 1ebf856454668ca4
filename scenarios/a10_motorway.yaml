name: a10_motorway
description: Real motorway interchange shipped with SUMO (A10 near Berlin, from OpenStreetMap); a leader 35-50 m ahead at motorway speed brakes hard to a stop.
network:
  file: "sumo:tools/game/A10KW/osm.net.xml"
demand:
  period_s: 1.5
  initial_vehicles: 60
  vehicle_mix: {car: 0.8, van: 0.05, truck: 0.15}
ego:
  route: ["264308383", "4054057", "264308376"]   # along the carriageway through the interchange
  depart_pos_m: 20
  depart_speed_mps: 15
  route_length_m: 800
duration_s: 80
seed: 0
events:
  - {kind: spawn_lead, at_s: 1.0, gap_m: [35, 50]}
  - {kind: lead_brake, at_s: [10, 20], decel_mps2: [6, 9], to_speed_mps: 0.0, hold_s: [2, 4]}
