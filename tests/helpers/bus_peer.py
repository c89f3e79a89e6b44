"""A second OS process on the bus, driven by tests/test_bus.py.

Joins the embedded hub (peer mode) or a router (client mode), then:
- declares the liveliness token ``alive/<name>``;
- serves DroneCommand queries on ``drone/d1/command`` (replies CommandAck, ok unless action is
  "emergency");
- waits for a telemetry subscriber and publishes ``--count`` DroneTelemetry messages for d1;
- prints one JSON line per step on stdout ("ready", "published") and exits cleanly when stdin
  reaches EOF or reads "quit".
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from groundstation import bus, keys
from groundstation import messages as m


def say(**fields: object) -> None:
    print(json.dumps(fields), flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--name", default="child")
    ap.add_argument("--hub-port", type=int)
    ap.add_argument("--router", help="client mode: router endpoint")
    ap.add_argument("--count", type=int, default=10)
    args = ap.parse_args()

    if args.router:
        cfg = bus.BusConfig.client([args.router])
    else:
        cfg = bus.BusConfig.peer(args.hub_port)
    fleet = args.fleet

    def on_command(cmd: m.DroneCommand) -> m.CommandAck:
        ok = cmd.action != "emergency"
        return m.CommandAck(
            request_id=cmd.request_id,
            drone=cmd.drone,
            ok=ok,
            error="" if ok else "refused in test",
            rtt_ms=1.5,
        )

    with bus.open_session(cfg) as session:
        token = bus.declare_alive(session, keys.alive(fleet, args.name))
        server = bus.serve(
            session, keys.command(fleet, "d1"), m.DroneCommand, on_command, src=args.name
        )
        pub = bus.Publisher(session, keys.telemetry(fleet, "d1"), m.DroneTelemetry, src=args.name)
        say(event="ready")
        if not pub.wait_for_subscribers(timeout_s=20.0):
            say(event="no_subscriber")
            return 3
        for i in range(args.count):
            pub.put(
                m.DroneTelemetry(
                    drone="d1",
                    velocity=m.Vec3(x=0.1 * i, y=0.0, z=0.0),
                    height_m=1.0,
                    yaw_deg=0.0,
                    battery_pct=90,
                    temp_low_c=40.0,
                    temp_high_c=45.0,
                    link_age_s=0.05,
                    flying=True,
                )
            )
        say(event="published", count=args.count, next_seq=pub.next_seq)
        for line in sys.stdin:
            if line.strip() == "quit":
                break
        server.close()
        pub.close()
        token.undeclare()
    say(event="closed")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
