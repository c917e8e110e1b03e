"""Processes as scoped resources: the launcher's process groups, the fork server, the lifeline that
ends a child with its parent.
"""
