"""`marvel security`: make and extend the secure profile's folder (layout: `shared.bus.security`).

    marvel security init DIR --team cf1,cf2,cf3,cf4 --hosts 10.0.0.1,base.local --launchers base,fleet,planning
    marvel security add DIR planner/cf5            # signed by DIR's CA; regenerates the router's ACL and users
    marvel security add DIR planner/cf1 --force    # rotation: new key, certificate and password

Then every command that opens a Zenoh session takes `--security DIR` (deploy/security.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from shared.bus.security import (
    add_instances,
    default_instances,
    identity_name,
    make_authority,
    parse_identity,
    router_hosts,
)


def _list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def add_security_arguments(p: argparse.ArgumentParser) -> None:
    """Options of `marvel security init|add`."""
    sub = p.add_subparsers(dest="security_cmd", required=True)
    i = sub.add_parser("init", help="a new CA, and a certificate, key and credential for every instance")
    i.add_argument("dir", help="the security folder to make")
    i.add_argument("--team", type=_list, default=["cf1", "cf2", "cf3", "cf4"],
                   help="agent ids, one planner/<agent> each (default cf1,cf2,cf3,cf4)")
    i.add_argument("--hosts", type=_list, default=[],
                   help="host names / IPs the router is reached at (its certificate's SANs; localhost and "
                   "127.0.0.1 are always added), e.g. 10.0.0.1,base.local")
    i.add_argument("--launchers", type=_list, default=["main", "base", "fleet", "planning"],
                   help="launcher instance ids: `marvel up --host NAME` (default main,base,fleet,planning; main, the "
                   "one-host launcher's, is always issued)")
    i.add_argument("--monitors", type=_list, default=["main"], help="monitor instance ids (default main)")
    i.add_argument("--days", type=int, default=365, help="validity of the instance certificates [days]")
    i.add_argument("--force", action="store_true",
                   help="replace an existing CA (every certificate it signed stops working)")
    a = sub.add_parser("add", help="issue more instances with DIR's CA; regenerates the router's ACL and users")
    a.add_argument("dir", help="a folder made by `marvel security init` (with its ca.key)")
    a.add_argument("instances", nargs="*", metavar="ROLE/INSTANCE",
                   help="e.g. planner/cf5 monitor/laptop (none: only regenerate the ACL and users)")
    a.add_argument("--hosts", type=_list, default=None, help="a new router's SANs (default: the folder's)")
    a.add_argument("--days", type=int, default=None, help="validity [days] (default: the folder's)")
    a.add_argument("--force", action="store_true", help="re-issue instances that exist (rotation)")


def cmd_security(args: argparse.Namespace) -> int:
    """Run `marvel security init|add`; errors are ConfigErrors (one line)."""
    root = Path(args.dir)
    if args.security_cmd == "init":
        # launcher/main (the one-host `marvel up --security DIR`) is always issued, whatever hosts are named
        ids = default_instances(args.team, ["main", *args.launchers], args.monitors)
        make_authority(root, ids, hosts=args.hosts, days=args.days, force=args.force)
        print(f"wrote {root}: a CA and {len(ids)} instances ({', '.join(identity_name(*x) for x in ids)}); "
              f"router SANs {', '.join(router_hosts(args.hosts))}")
    else:
        new = [parse_identity(t) for t in args.instances]
        ids = add_instances(root, new, hosts=args.hosts, days=args.days, force=args.force)
        what = ", ".join(identity_name(*x) for x in new) or "no new instance"
        print(f"{root}: issued {what}; regenerated the ACL and users of the routers ({len(ids)} instances); "
              "restart the router to load them")
    print(f"copy to each host {root}/ca.pem and only the {root}/ROLE/INSTANCE/ folders it runs; keep "
          f"{root}/ca.key off the swarm's hosts")
    return 0
