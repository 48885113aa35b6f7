"""``pointmill serve``, ``submit``, ``jobs``, ``status``, ``cancel`` and ``token``: thin over
:mod:`service.server` and :class:`service.client.Client`.

The client commands find the service with ``--url`` / ``$POINTMILL_URL`` (default
http://127.0.0.1:8000) and the token with ``--token`` / ``$POINTMILL_TOKEN``.
"""
from __future__ import annotations

import json
import os
import sys
import time


def _client_args(p):
    p.add_argument("--url", default=None, help="service URL (default $POINTMILL_URL or http://127.0.0.1:8000)")
    p.add_argument("--token", default=None, help="bearer token (default $POINTMILL_TOKEN)")


def register(sub):
    s = sub.add_parser("serve", help="run the pointmill service: HTTP API, job runners, schedules")
    s.add_argument("--config", help="service config file (TOML; default $POINTMILL_CONFIG)")
    s.add_argument("--host", help="listen address (default 127.0.0.1)")
    s.add_argument("--port", type=int, help="listen port (default 8000)")
    s.add_argument("--store", help="job store (SQLite path)")
    s.add_argument("--scheduler", help="Dask scheduler to join (default: a LocalCluster)")
    s.add_argument("--workers", type=int, dest="n_workers", help="LocalCluster worker processes")
    s.add_argument("--no-auth", action="store_true", help="accept requests without a token (trusted loopback only)")
    s.add_argument("--dashboard", action="store_true",
                   help="serve the Dask dashboard of the service's own LocalCluster, on --host (port: dashboard_port)")
    s.set_defaults(func=cmd_serve)

    p = sub.add_parser("submit", help="submit a job file to the service")
    p.add_argument("job", help="job file (TOML)")
    p.add_argument("--wait", action="store_true", help="wait for the job to end, showing progress")
    _client_args(p)
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("jobs", help="list the service's jobs")
    p.add_argument("--state", action="append", help="only jobs in this state (repeatable)")
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--json", action="store_true")
    _client_args(p)
    p.set_defaults(func=cmd_jobs)

    p = sub.add_parser("status", help="show one job: state, progress, chunks, errors")
    p.add_argument("id")
    p.add_argument("--json", action="store_true")
    p.add_argument("--report", action="store_true", help="print the finished job's report (JSON)")
    _client_args(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("cancel", help="cancel a job")
    p.add_argument("id")
    _client_args(p)
    p.set_defaults(func=cmd_cancel)

    t = sub.add_parser("token", help="create an API token (its hash goes into the tokens file)")
    t.add_argument("name", help="who the token is for")
    t.add_argument("--scopes", default="read,submit",
                   help="comma-separated: read, submit, admin (default read,submit; admin: cancel anyone's jobs)")
    t.add_argument("--tokens-file", help="tokens file (default: the config's tokens_file)")
    t.add_argument("--config", help="service config file")
    t.set_defaults(func=cmd_token)


def _client(args):
    from .client import Client

    url = args.url or os.environ.get("POINTMILL_URL") or "http://127.0.0.1:8000"
    token = args.token or os.environ.get("POINTMILL_TOKEN")
    return Client(url, token)


def cmd_serve(args) -> int:
    from .config import load_settings
    from .server import serve

    overrides = {"host": args.host, "port": args.port, "store": args.store, "scheduler": args.scheduler,
                 "n_workers": args.n_workers}
    if args.no_auth:
        overrides["auth"] = False
    if args.dashboard:
        overrides["dashboard"] = True
    settings = load_settings(args.config, **overrides)
    if settings.auth and not settings.all_tokens():
        print("pointmill: warning: no token is configured; every request will be refused "
              "(create one with 'pointmill token NAME', or use --no-auth on a trusted loopback)", file=sys.stderr)
    serve(settings)
    return 0


def _fmt_time(ts):
    return "-" if not ts else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ts))


def _line(d: dict) -> str:
    p = d.get("progress") or {}
    total = p.get("total")
    prog = f"{p.get('done', 0)}/{total if total is not None else '?'}"
    if p.get("failed"):
        prog += f" ({p['failed']} failed)"
    return f"{d['id']}  {d['state']:<10} {prog:<18} {_fmt_time(d.get('created_at'))}  {d.get('output')}"


def cmd_submit(args) -> int:
    with _client(args) as c:
        job = c.submit(args.job)
        print(job.id)
        if not args.wait:
            return 0
        st = job.wait(progress=True)
        print(f"{st.id}: {st.state}" + (f" ({st.error})" if st.error else ""))
        from .report import exit_code

        return exit_code(st.state)


def cmd_jobs(args) -> int:
    with _client(args) as c:
        jobs = c.jobs(state=args.state, limit=args.limit)
        if args.json:
            print(json.dumps([j._last.data for j in jobs], indent=2))
        else:
            for j in jobs:
                print(_line(j._last.data))
    return 0


def cmd_status(args) -> int:
    with _client(args) as c:
        job = c.job(args.id)
        if args.report:
            print(json.dumps(job.report(), indent=2))
            return 0
        d = job._last.data
        if args.json:
            print(json.dumps(d, indent=2))
            return 0
        p = d.get("progress") or {}
        print(_line(d))
        if p:
            eta = p.get("eta_s")
            print(f"  {(p.get('points_per_s') or 0) / 1e6:.2f} M points/s, "
                  f"time left {'?' if eta is None else f'{eta:.0f} s'}")
        if d.get("chunks"):
            print("  chunks: " + ", ".join(f"{k} {v}" for k, v in sorted(d["chunks"].items())))
        if d.get("error"):
            print(f"  error: {d['error']}")
        for e in d.get("errors", [])[:20]:
            print(f"  failed {e['key']} after {e['attempts']} attempt(s): {e['error']}")
    return 0


def cmd_cancel(args) -> int:
    with _client(args) as c:
        st = c.job(args.id).cancel()
        print(f"{st.id}: {st.state}" + (" (cancel requested)" if st.state == "running" else ""))
    return 0


def cmd_token(args) -> int:
    from .auth import add_token
    from .config import load_settings

    path = args.tokens_file
    if path is None:
        path = load_settings(args.config).tokens_file
    if path is None:
        print("pointmill: error: give --tokens-file or set tokens_file in the service config", file=sys.stderr)
        return 2
    try:
        token = add_token(path, args.name, [s.strip() for s in args.scopes.split(",") if s.strip()])
    except ValueError as exc:  # unknown scope, name taken
        print(f"pointmill: error: {exc}", file=sys.stderr)
        return 2
    print(token)
    print(f"(stored hashed in {path}; this is the only time the token is shown)", file=sys.stderr)
    return 0
