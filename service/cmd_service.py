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
    s.add_argument("--store", help="job store: a SQLite path or a postgresql:// URL (default pointmill-service.sqlite)")
    s.add_argument("--tokens-file", metavar="FILE", help="tokens file written by 'pointmill token NAME --tokens-file "
                                                         "FILE'; read again whenever it changes")
    s.add_argument("--scheduler", metavar="URL", help="Dask scheduler to join (default: a LocalCluster)")
    s.add_argument("--workers", type=int, dest="n_workers", help="LocalCluster worker processes (default: one per core)")
    s.add_argument("--no-auth", action="store_true", help="accept requests without a token (trusted loopback only)")
    s.add_argument("--dashboard", action="store_true",
                   help="serve the Dask dashboard of the service's own LocalCluster, on --host (port: dashboard_port)")
    s.set_defaults(func=cmd_serve)

    p = sub.add_parser("submit", help="submit a job file to the service; prints the job's id")
    p.add_argument("job", metavar="JOB.toml", help="job file (TOML)")
    p.add_argument("--mode", choices=["full", "resume", "incremental", "replace"],
                   help="what the job does to an existing output (default: the job file's mode, else full)")
    p.add_argument("--wait", action="store_true", help="wait for the job to end, showing progress; then print its "
                                                       "state and mosaic")
    _client_args(p)
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("jobs", help="list the service's jobs, newest first")
    p.add_argument("--state", action="append", choices=["queued", "running", "succeeded", "partial", "failed",
                                                        "cancelled"],
                   help="only jobs in this state (repeatable)")
    p.add_argument("--limit", type=int, default=50, help="at most this many jobs (default 50)")
    p.add_argument("--json", action="store_true", help="print the jobs as a JSON list, as the API returns them")
    _client_args(p)
    p.set_defaults(func=cmd_jobs)

    p = sub.add_parser("status", help="show one job: state, progress, chunks, errors")
    p.add_argument("id", nargs="?", metavar="JOB_ID", help="the job (default: the newest)")
    p.add_argument("--json", action="store_true", help="print the job as JSON, as the API returns it")
    p.add_argument("--report", action="store_true", help="print the finished job's report (JSON)")
    _client_args(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("cancel", help="cancel a job")
    p.add_argument("id", metavar="JOB_ID", help="the job to cancel")
    _client_args(p)
    p.set_defaults(func=cmd_cancel)

    t = sub.add_parser("token", help="create an API token (its hash goes into the tokens file)")
    t.add_argument("name", help="who the token is for")
    t.add_argument("--scopes", default="read,submit",
                   help="comma-separated: read, submit, admin (default read,submit; admin: cancel anyone's jobs)")
    t.add_argument("--tokens-file", metavar="FILE", help="tokens file (default: the config's tokens_file)")
    t.add_argument("--config", help="service config file whose tokens_file to use")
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
                 "n_workers": args.n_workers, "tokens_file": args.tokens_file}
    if args.no_auth:
        overrides["auth"] = False
    if args.dashboard:
        overrides["dashboard"] = True
    settings = load_settings(args.config, **overrides)
    if settings.auth and not settings.all_tokens():
        where = f" --tokens-file {settings.tokens_file}" if settings.tokens_file else " --tokens-file FILE"
        print(f"pointmill: warning: no token is configured yet; requests are refused until one is (create one with "
              f"'pointmill token NAME{where}': the service reads the file again when it changes), or use --no-auth "
              f"on a trusted loopback", file=sys.stderr)
    print(f"pointmill: serving http://{settings.host}:{settings.port} (API docs at /docs, map viewer at /viewer/); "
          f"jobs read under {', '.join(settings.input_roots)} and write under {', '.join(settings.output_roots)}",
          file=sys.stderr, flush=True)
    serve(settings)
    return 0


def _fmt_time(ts):
    return "-" if not ts else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(ts))


HEADER = f"{'ID':<24}  {'STATE':<10} {'CHUNKS':<18} {'CREATED':<19}  OUTPUT"


def _line(d: dict) -> str:
    p = d.get("progress") or {}
    total = p.get("total")
    prog = f"{p.get('done', 0)}/{total if total is not None else '?'}"
    if p.get("failed"):
        prog += f" ({p['failed']} failed)"
    return f"{d['id']:<24}  {d['state']:<10} {prog:<18} {_fmt_time(d.get('created_at')):<19}  {d.get('output')}"


def cmd_submit(args) -> int:
    from .spec import JobSpec

    spec = JobSpec.from_toml(args.job)
    if args.mode:
        spec = spec.model_copy(update={"mode": args.mode})
    with _client(args) as c:
        job = c.submit(spec)
        print(job.id, flush=True)
        if not args.wait:
            return 0
        st = job.wait(progress=True)
        p = st.progress
        print(f"{st.id}: {st.state}" + (f" ({st.error})" if st.error else "")
              + (f"; {p.get('done', 0)}/{p.get('total')} chunks" if p.get("total") is not None else ""))
        if st.state in ("succeeded", "succeeded_with_warnings", "partial"):
            print(f"mosaic: {st.data.get('output')}")
        from .report import exit_code

        return exit_code(st.state)


def cmd_jobs(args) -> int:
    with _client(args) as c:
        jobs = c.jobs(state=args.state, limit=args.limit)
        if args.json:
            print(json.dumps([j._last.data for j in jobs], indent=2))
        elif not jobs:
            print("no jobs" + (f" in state {', '.join(args.state)}" if args.state else ""), file=sys.stderr)
        else:
            print(HEADER)
            for j in jobs:
                print(_line(j._last.data))
    return 0


def cmd_status(args) -> int:
    from .errors import JobNotFoundError

    with _client(args) as c:
        if args.id is None:
            newest = c.jobs(limit=1)
            if not newest:
                raise JobNotFoundError("(the service has no job yet)")
            job = c.job(newest[0].id)
        else:
            job = c.job(args.id)
        if args.report:
            print(json.dumps(job.report(), indent=2))
            return 0
        d = job._last.data
        if args.json:
            print(json.dumps(d, indent=2))
            return 0
        p = d.get("progress") or {}
        print(HEADER)
        print(_line(d))
        if p:
            from .progress import mpts

            eta = p.get("eta_s")
            print(f"  {mpts(p.get('points_per_s') or 0)} M points/s, "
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
