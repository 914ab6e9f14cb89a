"""A network namespace joined to the host by a veth pair, for link-fault tests (root only).

The host end is ``10.213.<k>.1``, the namespace end ``10.213.<k>.2``: addresses that exist only
on this machine, inside a namespace the test creates and removes itself.
"""

import os
import shutil
import subprocess


def available():
    return os.geteuid() == 0 and shutil.which("ip") is not None


def _ip(*args):
    subprocess.run(["ip", *args], check=True, capture_output=True)


class Netns:
    def __init__(self, k=77):
        self.name, self.host_if, self.ns_if = f"mintrl-t{k}", f"mtv{k}h", f"mtv{k}n"
        self.host_ip, self.ns_ip = f"10.213.{k}.1", f"10.213.{k}.2"

    def __enter__(self):
        self.close()
        _ip("netns", "add", self.name)
        _ip("link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if)
        _ip("link", "set", self.ns_if, "netns", self.name)
        _ip("addr", "add", f"{self.host_ip}/30", "dev", self.host_if)
        _ip("link", "set", self.host_if, "up")
        _ip("-n", self.name, "addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if)
        _ip("-n", self.name, "link", "set", self.ns_if, "up")
        _ip("-n", self.name, "link", "set", "lo", "up")
        return self

    def prefix(self):
        """Command prefix running a program inside the namespace."""
        return ["ip", "netns", "exec", self.name]

    def link(self, up):
        _ip("link", "set", self.host_if, "up" if up else "down")

    def close(self):
        subprocess.run(["ip", "link", "del", self.host_if], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True)

    def __exit__(self, *exc):
        self.close()
