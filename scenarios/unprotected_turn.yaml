name: unprotected_turn
description: The ego turns left from a minor road across two-lane major-road traffic at an unsignalised junction with crossings.
network:
  plain: {nodes: nets/cross.nod.xml, edges: nets/cross.edg.xml, connections: nets/cross.con.xml}
  options: {default.lanewidth: 3.5}
demand:
  period_s: null
  initial_vehicles: 8
  vehicle_mix: {car: 0.85, van: 0.05, bus: 0.05, bicycle: 0.05}
  pedestrian_period_s: 6.0
  flows:
    - {from: WC, to: CE, vehs_per_hour: 700}
    - {from: EC, to: CW, vehs_per_hour: 700}
    - {from: NC, to: CS, vehs_per_hour: 150}
ego:
  route: [SC, CW]
  depart_pos_m: 150
  depart_speed_mps: 8
duration_s: 45
seed: 0
