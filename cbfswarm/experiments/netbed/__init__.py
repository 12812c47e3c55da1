"""A multi-host test bed on one Linux machine: network namespaces, veth links, a bridge,
and real link faults.

Each host is a network namespace with one interface ``eth0`` on a private subnet
(``198.51.100.0/24``, a documentation range, TEST-NET-2: the base station is
``198.51.100.10``, robot *i* is ``198.51.100.(21 + i)``). Every ``eth0`` is one end of a veth
pair whose other end is a port of a bridge, and the bridge lives in a namespace of its
own (the "switch"), so nothing of the bed appears in the machine's own network stack:
no address, route or interface of it is visible outside, and no packet can leave.

Faults are real, in the kernel's packet path of a robot's link:

- **down / up**: the switch port of the robot goes down (its ``eth0`` loses carrier,
  as when a robot leaves the Wi-Fi) and comes back;
- **loss, delay, jitter, reordering**: each direction of the link goes through an
  iptables NFQUEUE rule in the robot's namespace (``OUTPUT``: uplink, ``INPUT``:
  downlink) served by :mod:`.linkem`, which drops or holds each
  packet (netem's semantics; ``sch_netem`` is not built into every kernel, NFQUEUE is
  part of netfilter).

Everything the bed creates is named ``cbfbed-<pid>x<n>-<host>`` (the creating process's
PID): :func:`~.bed.remove_leftovers` deletes the namespaces of beds whose creator is gone (a
crashed run), and :meth:`~.bed.Bed.destroy` removes a bed's own, whatever state it is in.
Processes started with :meth:`~.bed.Bed.start` are stopped by PID before the namespaces go.

Needs root, ``ip`` (iproute2) and, for loss/delay, ``iptables``. :func:`~.bed.bed_unavailable`
says why a machine cannot run it (tests skip with that reason).

Modules: :mod:`.bed` (namespaces, links, faults), :mod:`.linkem` (the NFQUEUE link
emulator), :mod:`.rehearsal` (a swarm deployed on a bed), ``__main__`` (the command line,
``scripts/netbed``: ``python -m cbfswarm.experiments.netbed --help``).
"""

from cbfswarm.experiments.netbed.bed import (
    BASE,
    PREFIX,
    SUBNET,
    Bed,
    BedError,
    Host,
    bed_unavailable,
    remove_leftovers,
)
from cbfswarm.experiments.netbed.linkem import LinkFaults
from cbfswarm.experiments.netbed.rehearsal import ROUTER_PORT, Rehearsal, RehearsalResult

__all__ = [
    "BASE",
    "PREFIX",
    "ROUTER_PORT",
    "SUBNET",
    "Bed",
    "BedError",
    "Host",
    "LinkFaults",
    "Rehearsal",
    "RehearsalResult",
    "bed_unavailable",
    "remove_leftovers",
]
