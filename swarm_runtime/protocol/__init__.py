"""The runtime's rules, with no network, no clock and no files: what an agent and the simulation
server wait for, what is fresh, when to act. The nodes feed them deliveries and clock readings.
"""
