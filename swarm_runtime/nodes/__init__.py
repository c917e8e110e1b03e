"""The runtime's processes as thin Zenoh loops: open the session, declare, feed the protocol core,
send what it says. They import NumPy, msgpack and zenoh but never torch, so a hundred agent
processes fit in memory and start fast.
"""
