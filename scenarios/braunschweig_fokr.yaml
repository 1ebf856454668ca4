name: braunschweig_fokr
description: Real network shipped with SUMO (Braunschweig research airport area, with crossings and walking areas); a double-parked vehicle and a braking leader.
network:
  file: "sumo:tools/game/fokr_bs_demo/fokr_bs.net.xml.gz"
demand:
  period_s: 3.0
  initial_vehicles: 15
  vehicle_mix: {car: 0.8, van: 0.05, truck: 0.05, bus: 0.03, motorcycle: 0.03, bicycle: 0.04}
  pedestrian_period_s: 5.0
ego:
  random_route_m: 450
  random_route_dirs: [s, r, R]
  route_length_m: 200
duration_s: 150
seed: 0
events:
  - {kind: stopped_vehicle, at_s: [2, 10], ahead_of_ego_m: [40, 100], type: [car, van], hold_s: [2, 4], release_gap_m: 30}

