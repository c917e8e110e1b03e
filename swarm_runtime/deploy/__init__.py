"""Deployments to separate hosts: plans (TLS, credentials, per-identity ACL) and router-log denials."""
