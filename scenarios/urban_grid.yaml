# Urban 4x4 grid with signalised intersections, sidewalks, crossings and a car park.
# This file documents every scenario key; the other scenarios use the same schema.
name: urban_grid
description: 4x4 signalised grid, two lanes per direction, random traffic; a double-parked van blocks the ego's lane at a seed-drawn spot.
network:
  # Exactly one of: file (a .net.xml, relative to this file or "sumo:<path inside the SUMO wheel>"),
  # plain (nodes/edges[/connections/types] XML built with netconvert) or netgenerate (its options).
  netgenerate:
    grid: true
    grid.number: 4
    grid.length: 150
    grid.attach-length: 100
    default.lanenumber: 2
    default.lanewidth: 3.5
    default-junction-type: traffic_light
    tls.cycle.time: 40     # short signal cycles: a red wait fits the episode's timeout
    sidewalks.guess: true
    crossings.guess: true
    no-turnarounds: true
    seed: 1
  additional: [nets/grid_parking.add.xml]   # SUMO additional files (parking polygons, parkingAreas)
demand:
  period_s: 2.0            # mean gap between random trips (null = none)
  initial_vehicles: 30     # trips inserted at t=0 anywhere on the network
  fringe_factor: 5         # weight of fringe edges as trip ends
  sigma: 0.5               # driver imperfection of background traffic
  vehicle_mix: {car: 0.8, van: 0.06, truck: 0.04, bus: 0.03, motorcycle: 0.04, bicycle: 0.03}
  pedestrian_period_s: 4.0 # mean gap between random pedestrian walks (null = none)
ego:
  random_route_m: 450      # or: route: [edge ids]
  random_route_dirs: [s]     # turns a random route may take (SUMO dir): straight through the signals
  depart_pos_m: 5
  depart_speed_mps: 0
  route_length_m: 300      # the route ends this far past the start (m); default: its last edge
duration_s: 150            # simulated time of an episode: the route at the limit, plus signal waits
step_length_s: 0.1
seed: 0
events:                    # scripted hazards; a [lo, hi] value is drawn per episode seed
  - {kind: stopped_vehicle, at_s: [2, 8], ahead_of_ego_m: [40, 120], type: van, hold_s: [2, 4], release_gap_m: 30}

