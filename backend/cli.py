"""needle-console command line: run (backend + console), backend, console."""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time

from backend.config import ConfigError, Settings


def _add_net_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; anything else needs NEEDLE_CONSOLE_TOKEN)")
    p.add_argument("--api-port", type=int, default=None, help="API port (default 8000)")
    p.add_argument("--console-port", type=int, default=None, help="viser console port (default 8080)")


def _add_plant_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default=None,
                   help="simulated plant preset: brain-phantom, pork-ribs, homogeneous (or NEEDLE_CONSOLE_PRESET)")
    p.add_argument("--tissue", default=None, metavar="FILE", help="tissue TOML/JSON file (replaces the preset's tissue)")
    p.add_argument("--operator", default=None, metavar="POLICY",
                   help="simulated operator policy (cycle, constant, move-pause-move, stop-after-puncture, "
                        "manual: driven live from the console / POST /api/operator)")
    p.add_argument("--replay", default=None, metavar="FILE",
                   help="show a recording (MCAP) like a live run: no actuator, speed x0.25-x8 and pause from the console")


def _settings(args: argparse.Namespace) -> Settings:
    """Settings from the environment and the CLI; with --replay, the recording's configuration."""
    settings = Settings.build(host=args.host, api_port=args.api_port, console_port=args.console_port,
                              preset=None if args.replay else args.preset, tissue_file=None if args.replay else args.tissue)
    if args.operator and not args.replay:
        settings = settings.replace(operator=dataclasses.replace(settings.operator, policy=args.operator))
    if not args.replay:
        return settings
    if args.preset or args.tissue or args.operator:
        raise ConfigError("--replay uses the recorded configuration; drop --preset/--tissue/--operator")
    from backend.recording.replay import live_settings

    try:
        return live_settings(args.replay, settings)
    except (ValueError, KeyError, TypeError) as exc:  # RecordingFormatError, ConfigError, a foreign configuration
        raise ConfigError(f"--replay: {exc}") from None


def _client_host(host: str) -> str:
    return "127.0.0.1" if host in ("0.0.0.0", "::", "") else host


def _serve(settings: Settings, on_started=None) -> None:
    """Serve the API (and, through its lifespan, the loop process) until SIGINT/SIGTERM."""
    import uvicorn

    from backend.api.app import create_app

    config = uvicorn.Config(create_app(settings), host=settings.api.host, port=settings.api.api_port,
                            log_level="warning", timeout_graceful_shutdown=1, ws_ping_interval=None)
    server = uvicorn.Server(config)
    if on_started is not None:
        def watch() -> None:
            while not server.started and not server.should_exit:
                time.sleep(0.05)
            if server.started:
                on_started()
        threading.Thread(target=watch, daemon=True, name="startup-watch").start()
    server.run()
    if not server.started:
        raise SystemExit(f"needle-console: could not serve the API on {settings.api.host}:{settings.api.api_port}")


def _console_cmd(settings: Settings) -> tuple[list[str], dict[str, str]]:
    api = f"http://{_client_host(settings.api.host)}:{settings.api.api_port}"
    cmd = [sys.executable, "-m", "console", "--api-url", api, "--host", settings.api.host,
           "--port", str(settings.api.console_port)]
    env = dict(os.environ, NEEDLE_CONSOLE_CLIENT_TOKEN=settings.api.operator_token)
    return cmd, env


def _print_urls(settings: Settings, with_console: bool) -> None:
    h = _client_host(settings.api.host)
    a = settings.api
    lines = ["", "needle-console is running (simulated plant)" if settings.plant == "sim" else
             f"needle-console is replaying {settings.plant.partition(':')[2]} (no actuator)"
             if settings.plant.startswith("replay:") else "needle-console is running"]
    if with_console:
        lines.append(f"  console     http://{h}:{a.console_port}/")
    lines += [
        f"  API docs    http://{h}:{a.api_port}/docs",
        f"  status page http://{h}:{a.api_port}/?token={a.operator_token}",
        f"  supervisor  http://{h}:{a.api_port}/supervisor.html?token={a.supervisor_token}",
        f"  operator token    {a.operator_token}",
        f"  supervisor token  {a.supervisor_token}",
        "  Ctrl-C stops everything.",
        "",
    ]
    print("\n".join(lines), flush=True)


def cmd_backend(args: argparse.Namespace) -> int:
    settings = _settings(args)
    _serve(settings, on_started=lambda: _print_urls(settings, with_console=False))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    settings = _settings(args)
    cmd, env = _console_cmd(settings)
    # The console retries until the API answers, so it may start first.
    console = subprocess.Popen(cmd, env=env)
    try:
        _serve(settings, on_started=lambda: _print_urls(settings, with_console=True))
    finally:
        if console.poll() is None:
            console.send_signal(signal.SIGTERM)
            try:
                console.wait(1.0)
            except subprocess.TimeoutExpired:
                console.kill()
                console.wait()
    return 0


def cmd_console(args: argparse.Namespace) -> int:
    # Run the viser console as its own program: the backend package never imports viser.
    argv = [sys.executable, "-m", "console", "--api-url", args.api_url, "--host", args.host or "127.0.0.1",
            "--port", str(args.console_port or 8080)]
    if args.token:
        argv += ["--token", args.token]
    os.execv(sys.executable, argv)
    return 0  # pragma: no cover


# Subcommands owned by other packages: each module exposes `register(subparsers)` and adds
# its own parser(s) with `set_defaults(func=...)`. `evaluate` is a group: modules in
# EVALUATE_MODULES add sub-subcommands to it (evaluate alpha / estimator / detector ...).
COMMAND_MODULES: tuple[str, ...] = ("backend.trials.cli", "backend.recording.cli", "backend.plant.simulate",
                                     "backend.trials.study")
EVALUATE_MODULES: tuple[str, ...] = ("backend.estimation.cli_evaluate", "backend.control.cli_evaluate")


def _register_modules(sub, modules: tuple[str, ...]) -> None:
    import importlib

    for name in modules:
        importlib.import_module(name).register(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="needle-console", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _register_modules(sub, COMMAND_MODULES)
    if EVALUATE_MODULES:
        ev = sub.add_parser("evaluate", help="offline evaluations that reproduce the papers' figures and tables")
        _register_modules(ev.add_subparsers(dest="evaluation", required=True), EVALUATE_MODULES)
    p = sub.add_parser("run", help="backend (loop + API) and the viser console, on the simulated plant")
    _add_net_args(p)
    _add_plant_args(p)
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("backend", help="loop process + API only")
    _add_net_args(p)
    _add_plant_args(p)
    p.set_defaults(func=cmd_backend)
    p = sub.add_parser("console", help="the viser console, a client of a running backend")
    _add_net_args(p)
    p.add_argument("--api-url", default="http://127.0.0.1:8000")
    p.add_argument("--token", default=None, help="operator token (or NEEDLE_CONSOLE_CLIENT_TOKEN)")
    p.set_defaults(func=cmd_console)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"needle-console: configuration error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())

