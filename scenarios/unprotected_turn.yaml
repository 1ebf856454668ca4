name: unprotected_turn
description: The ego turns left from a minor road across two-lane major-road traffic at an unsignalised junction; crossing vehicles arrive at seed-drawn times.
network:
  plain: {nodes: nets/cross.nod.xml, edges: nets/cross.edg.xml, connections: nets/cross.con.xml}
  options: {default.lanewidth: 3.5}
demand:
  period_s: null
  initial_vehicles: 6
  vehicle_mix: {car: 0.85, van: 0.05, bus: 0.05, bicycle: 0.05}
  pedestrian_period_s: 6.0
  flows:
    - {from: WC, to: CE, vehs_per_hour: 450}
    - {from: EC, to: CW, vehs_per_hour: 450}
    - {from: NC, to: CS, vehs_per_hour: 100}
ego:
  route: [SC, CW]
  depart_pos_m: 150
  depart_speed_mps: 8
  route_length_m: 230
duration_s: 60
seed: 0
events:
  # crossing traffic from the left and the right, timed to meet the ego at the conflict area
  - {kind: spawn_vehicle, at_s: [3, 9], edge: WC, lane: [1, 2], pos_m: [120, 220], speed_mps: [10, 13], to_edge: CE}
  - {kind: spawn_vehicle, at_s: [3, 9], edge: EC, lane: [1, 2], pos_m: [120, 220], speed_mps: [10, 13], to_edge: CW}
