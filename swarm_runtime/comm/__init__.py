"""Communication over Eclipse Zenoh: sessions, key expressions, typed messages, link impairment.

Only this package and the runtime processes import zenoh; model, stability and
tasks never do.
"""
