"""Zenoh sessions and small typed pub/sub, query and liveliness helpers.

How processes find each other (multicast scouting is OFF everywhere)
--------------------------------------------------------------------
**Peers (one machine, no authentication).** One process is the *hub*: it opens
``BusConfig.hub()`` and listens on a fixed loopback port (``tcp/127.0.0.1:7447`` by default,
:data:`DEFAULT_HUB_PORT`). Every other process opens the default ``BusConfig()``: a peer that
listens on ``tcp/127.0.0.1:0`` (a free port the OS picks) and *connects* to the hub. Gossip
scouting (on by default, unicast over the hub link) tells each peer the others' locators, so the
peers then open direct links to each other: a full mesh on loopback, which is what Zenoh's default
peer-to-peer routing needs. Consequences, all tested in ``tests/test_bus.py``:

- start order does not matter: a peer retries the hub (every ``connect_retry_s`` at first, backing
  off to 1 s) until it is up;
- once the mesh is built, the hub may exit: the other peers keep talking directly;
- any process can be the hub, and ``groundstation router`` listening on the hub port works as
  well (peers then also route through it);
- two hubs on one port: the second ``open_session`` raises :class:`BusError`;
- ``open_session`` in peer mode may block up to Zenoh's ``scouting/delay`` (0.5 s) while it
  discovers; set ``overrides={"scouting/delay": 50}`` (ms) where start-up time matters.

**The launcher's bus (``groundstation demo | dryrun | run``).** Authenticated: the launcher's hub
is a router with usrpwd and the ACL of :mod:`groundstation.acl`, and every process it starts is
its client (``--bus-mode client``) with its role's identity in ``GS_BUS_USER`` /
``GS_BUS_PASSWORD``. Peers would link to each other directly, so each would have to accept the
others' credentials; clients talk only through the one router that holds them.

**Multi-machine (client mode).** Run ``groundstation router`` (a Zenoh session in router mode, see
:mod:`groundstation.router`) and open every process with
``BusConfig(mode="client", connect=["tcp/<router-host>:7447"], listen=[])``; a client talks only
through its router. Optional ``user``/``password`` use Zenoh's usrpwd authentication against a
router that has a credentials dictionary.

Threads
-------
Zenoh calls subscriber and queryable callbacks on its own threads. :func:`subscribe` decodes and
validates there and calls your callback; nothing raised by decode or by your callback escapes into
Zenoh (it is logged, rate-limited, and counted in the subscription's :class:`DecodeStats` under
reason ``callback_error``). Keep callbacks short (hand work to a queue). :func:`serve` answers
queries on a worker thread of its own, so a slow handler (a Tello takeoff) never blocks Zenoh.

Always close sessions (``with open_session(cfg) as s:``): a session with a callback subscriber can
hang interpreter exit otherwise (zenoh starts a non-daemon Python thread for callbacks). As a
safety net, sessions opened by :func:`open_session` that are still open when the main thread
finishes are closed by a hook that runs before the interpreter joins threads.
"""

from __future__ import annotations

from groundstation.bus.alive import (
    AliveWatch,
    alive_now,
    declare_alive,
    watch_alive,
)

# One module per job: config (endpoints, BusConfig), session (open and close), pubsub (typed
# publish / subscribe), query (commands with an ack), alive (liveliness tokens).
from groundstation.bus.config import (  # noqa: F401
    DEFAULT_HUB_ENDPOINT,
    DEFAULT_HUB_PORT,
    LOOPBACK_ANY_PORT,
    MODES,
    WAIT_BEFORE_DROP_US,
    BusConfig,
    BusError,
    validate_endpoint,
)
from groundstation.bus.pubsub import (  # noqa: F401
    Publisher,
    RawSubscription,
    Subscription,
    declare_raw_publisher,
    subscribe,
    subscribe_raw,
)
from groundstation.bus.query import (  # noqa: F401
    Requester,
    Server,
    serve,
    wait_for_queryable,
)
from groundstation.bus.session import (  # noqa: F401
    ENV_PASSWORD,
    ENV_USER,
    open_session,
    process_config,
    wait_for_peers,
)

__all__ = [
    "DEFAULT_HUB_ENDPOINT",
    "DEFAULT_HUB_PORT",
    "LOOPBACK_ANY_PORT",
    "AliveWatch",
    "BusConfig",
    "BusError",
    "Publisher",
    "Requester",
    "Server",
    "Subscription",
    "alive_now",
    "declare_alive",
    "declare_raw_publisher",
    "open_session",
    "serve",
    "subscribe",
    "subscribe_raw",
    "validate_endpoint",
    "wait_for_peers",
    "watch_alive",
]
