"""Hosts made of Linux network namespaces, for the tests and benchmarks of a site over several
machines (root only): ``<tag>-<host>`` namespaces joined by veth pairs to a bridge in a fourth,
``<tag>-sw``, host ``i`` at ``10.<n>.0.<i+1>/24`` -- no address outside the namespaces made here,
nothing on the machine's own interfaces. :meth:`Net.down` removes everything.
"""

from __future__ import annotations

import os
import secrets
import subprocess

HOSTS: tuple[str, ...] = ("ground", "companion", "robots")


def _sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, check=check)


class Net:
    """Namespaces ``<tag>-<host>`` on a bridge in ``<tag>-sw``, host i at 10.<n>.0.<i+1>/24."""

    def __init__(self, hosts: tuple[str, ...] = HOSTS):
        self.hosts = hosts
        self.tag = f"sk{secrets.token_hex(3)}"
        self.subnet = f"10.{200 + secrets.randbelow(50)}.0"
        self.ns = {h: f"{self.tag}-{h}" for h in hosts}
        self.address = {h: f"{self.subnet}.{i + 1}" for i, h in enumerate(hosts)}
        self.made: list[str] = []

    def up(self) -> None:
        sw = f"{self.tag}-sw"
        for ns in (sw, *self.ns.values()):
            _sh("ip", "netns", "add", ns)
            self.made.append(ns)
            _sh("ip", "-n", ns, "link", "set", "lo", "up")
        _sh("ip", "-n", sw, "link", "add", "br0", "type", "bridge")
        _sh("ip", "-n", sw, "link", "set", "br0", "up")
        for i, h in enumerate(self.hosts):
            a, b = f"{self.tag}h{i}", f"{self.tag}s{i}"
            _sh("ip", "link", "add", a, "netns", self.ns[h], "type", "veth", "peer", "name", b, "netns", sw)
            _sh("ip", "-n", self.ns[h], "addr", "add", f"{self.address[h]}/24", "dev", a)
            _sh("ip", "-n", self.ns[h], "link", "set", a, "up")
            _sh("ip", "-n", sw, "link", "set", b, "master", "br0")
            _sh("ip", "-n", sw, "link", "set", b, "up")

    def link(self, host: str, up: bool) -> None:
        i = self.hosts.index(host)
        _sh("ip", "-n", self.ns[host], "link", "set", f"{self.tag}h{i}", "up" if up else "down")

    def run(self, host: str, *cmd: str, **kw):
        return subprocess.run(["ip", "netns", "exec", self.ns[host], *cmd], capture_output=True, text=True, **kw)

    def popen(self, host: str, *cmd: str):
        return subprocess.Popen(["ip", "netns", "exec", self.ns[host], *cmd], stdout=subprocess.PIPE,
                                stderr=subprocess.DEVNULL, stdin=subprocess.PIPE, text=True)

    def write_site(self, directory, fleet: str, place: dict[str, list[str]], scenario: str = "fig5"):
        """Certificates (the router's naming the address of the host that runs it) and a site file
        placing ``place[host]`` on each host; returns the site file's path."""
        import json
        from pathlib import Path

        from .certs import init

        d = Path(directory)
        router = next(h for h, services in place.items() if "router" in services)
        init(d / "tls", fleet=fleet, hosts=[self.address[router]])
        hosts = "\n".join(f'[hosts.{h}]\naddress = "{self.address[h]}"\nservices = {json.dumps(place[h])}\n'
                          for h in self.hosts)
        path = d / "site.toml"
        path.write_text(f'fleet = "{fleet}"\nscenario = "{scenario}"\ncerts = "tls"\nport = 7447\n{hosts}')
        return path

    def up_site(self, site, runs, *flags: str) -> None:
        """`skyherd up --site` on every host, inside its namespace; run dirs ``runs/run-<host>``."""
        import sys

        # All at once, as hosts booting together would: services wait for the router by themselves.
        procs = {h: subprocess.Popen(["ip", "netns", "exec", self.ns[h], sys.executable, "-m", "skyherd.services.cli",
                                      "up", "--site", str(site), "--host", h, "--run-dir", f"{runs}/run-{h}", *flags],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for h in self.hosts}
        failed = []
        for h, p in procs.items():
            out, err = p.communicate(timeout=120)
            if p.returncode:
                failed.append(f"{h}: {err.strip()[-800:]}")
        if failed:
            raise RuntimeError("skyherd up failed on " + "; ".join(failed))

    def down_site(self, runs) -> None:
        """`skyherd down` on every host that has a stack up in ``runs``."""
        import os
        import sys

        for h in self.hosts:
            if os.path.exists(f"{runs}/run-{h}/supervisord.pid"):
                self.run(h, sys.executable, "-m", "skyherd.services.cli", "down", "--run-dir", f"{runs}/run-{h}",
                         timeout=60)

    def down(self) -> None:
        for ns in self.made:
            _sh("ip", "netns", "del", ns, check=False)


def can_make_namespaces() -> str | None:
    """None if this process can make network namespaces, else why not."""
    import shutil

    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) to make network namespaces with"
    probe = f"skprobe{secrets.token_hex(3)}"
    r = _sh("ip", "netns", "add", probe, check=False)
    if r.returncode:
        return f"`ip netns add` failed: {r.stderr.strip()}"
    _sh("ip", "netns", "del", probe, check=False)
    return None
