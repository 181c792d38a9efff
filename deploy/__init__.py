"""Deployment: what starts, watches and stops a stack (launcher, supervisor, monitor,
stack_run), what spans several hosts (site files, certificates, the router's ACL, namespace
hosts for tests), and the files shipped for it: the supervisord templates, the Zenoh router
configuration for real hosts, systemd units."""
