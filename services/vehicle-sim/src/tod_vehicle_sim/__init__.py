"""vehicle-sim: vectorized physics of an electric last-mile delivery van.

``params`` holds the vehicle parameters (``preset("ev1" | "ev2" | "ev4")``) and their
stacked fleet form, ``physics`` the pure 10 Hz ``step`` over N vehicles, ``bench`` a
timing benchmark (``python -m tod_vehicle_sim.bench``).
"""
