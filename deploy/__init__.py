"""Deployment files shipped with the package: the supervisord template, the Zenoh router
configuration for real hosts, and systemd units."""
