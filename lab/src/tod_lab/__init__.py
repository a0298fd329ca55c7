"""PCADS lab: the live stack's own code run in-process, faster than real time.

Simulation, datasets, training and evaluation reuse the services' pure cores
(vehicle physics, driver, the MITM relay with its attack model, the detector
core): one implementation of each, never a copy.
"""
