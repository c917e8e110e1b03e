"""Deployment assets: router and host configs, launch scripts."""
