"""The TCP addresses a process tree listens on, read from /proc (Linux): the tests' check that a local Ray
instance stays on the loopback address."""
import ipaddress
import os
from pathlib import Path


def listening_addresses(root: int) -> set[str]:
    """The local addresses of the TCP sockets that process ``root`` and its descendants listen on (Linux /proc)."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parents[int(stat.parent.name)] = int(fields[1])
    family, todo = set(), [root]
    while todo:
        pid = todo.pop()
        family.add(pid)
        todo += [p for p, parent in parents.items() if parent == pid and p not in family]
    inodes = set()
    for pid in family:
        for fd in Path(f"/proc/{pid}/fd").glob("*"):
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    out = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] == "0A" and fields[9] in inodes:  # LISTEN, by the socket's inode
                raw = bytes.fromhex(fields[1].split(":")[0])  # 32-bit words in little-endian order
                address = ipaddress.ip_address(b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4)))
                out.add(str(getattr(address, "ipv4_mapped", None) or address))
    return out
