"""The viser console: 3D needle view, live force graph, phase, and the "Membrane detected" button.

A client of the backend API: telemetry comes in over WS /api/stream, presses go out as
POST /api/press with the operator token.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time

import viser

from backend.api.schemas import EventMsg, FrameMsg, HelloMsg
from console.client import ApiError, BackendClient
from console.graphs import ForceGraph
from console.scene import NeedleScene

RENDER_HZ = 15.0


class ConsoleApp:
    def __init__(self, client: BackendClient, host: str, port: int) -> None:
        self.client = client
        self.server = viser.ViserServer(host=host, port=port, label="needle-console")
        real = self.server.get_port()
        if real != port:
            self.server.stop()
            raise SystemExit(f"console: port {port} is taken (viser would have used {real}); pick another --port")
        self.port = real
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self._last = None
        self._phase = "—"
        self._link = "connecting"
        self._alarm: str | None = None
        self._dirty = True
        gui = self.server.gui
        self.status = gui.add_markdown("Connecting to the backend…")
        self.button = gui.add_button("Membrane detected", color="red", hint="Press as soon as you feel a membrane")
        self.ack = gui.add_markdown("No press yet.")
        self.graph = ForceGraph(self.server)
        self.scene = NeedleScene(self.server)
        self.button.on_click(lambda _event: self._press())

    # -- inputs ------------------------------------------------------------------------
    def _press(self) -> None:
        try:
            ack = self.client.press()
        except (ApiError, OSError, Exception) as exc:  # noqa: BLE001 - shown to the user, never swallowed
            self.ack.content = f"**Press not recorded:** {exc}"
            return
        self.ack.content = (f"**Press #{ack.press_id} acknowledged** at needle depth "
                            f"**{ack.tip_depth_m * 1e3:.2f} mm** (loop time {ack.loop_time_s:.3f} s)")

    def _on_message(self, msg) -> None:
        if isinstance(msg, FrameMsg):
            self.graph.add(msg)
            with self._lock:
                self._last = msg.last
                self._phase = msg.last.phase
                self._dirty = True
        elif isinstance(msg, EventMsg):
            with self._lock:
                if msg.kind in ("alarm", "estop"):
                    self._alarm = f"{msg.priority} priority: {msg.message}"
                elif msg.kind == "alarm_ack":
                    self._alarm = None
                self._dirty = True
        elif isinstance(msg, HelloMsg):
            self.scene.configure(msg.tissue_thickness_m, msg.tip_to_shaft_m)

    def _on_status(self, text: str) -> None:
        with self._lock:
            self._link = text
            self._dirty = True

    # -- output ------------------------------------------------------------------------
    def _render(self) -> None:
        with self._lock:
            last, link, alarm, dirty = self._last, self._link, self._alarm, self._dirty
            self._dirty = False
        if not dirty:
            return
        if last is not None:
            self.scene.set_tip_depth(last.tip_depth_m)
            lines = [
                f"### Needle depth: {last.tip_depth_m * 1e3:.2f} mm",
                f"**Phase:** {last.phase} &nbsp; **Loop time:** {last.t_s:.2f} s",
                f"**Tip:** {last.tip_force_n * 1e3:.0f} mN &nbsp; **Shaft:** {last.shaft_force_n * 1e3:.0f} mN "
                f"&nbsp; **Hand:** {last.hand_force_n:.2f} N",
                f"**Feedback:** {last.mode}, α = {last.alpha:g} &nbsp; **Safety:** {last.safety}",
            ]
        else:
            lines = ["Waiting for telemetry…"]
        if alarm:
            lines.append(f"**ALARM ({alarm})** — acknowledge on the supervisor page")
        lines.append(f"<small>backend link: {link}</small>")
        self.status.content = "\n\n".join(lines)
        self.graph.render()

    def run(self) -> None:
        reader = threading.Thread(target=self.client.follow_stream, args=(self._on_message, self.stop, self._on_status),
                                  daemon=True, name="stream-reader")
        reader.start()
        parent = os.getppid()
        period = 1.0 / RENDER_HZ
        while not self.stop.is_set():
            t0 = time.monotonic()
            self._render()
            if os.getppid() != parent:
                break  # launched by `needle-console run` and the parent is gone
            self.stop.wait(max(0.0, period - (time.monotonic() - t0)))
        self.stop.set()
        reader.join(timeout=1.0)
        self.server.stop()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="needle-console console")
    p.add_argument("--api-url", default="http://127.0.0.1:8000")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--token", default=None)
    args = p.parse_args(argv)
    token = args.token or os.environ.get("NEEDLE_CONSOLE_CLIENT_TOKEN") or os.environ.get("NEEDLE_CONSOLE_OPERATOR_TOKEN")
    if not token:
        print("console: an operator token is required (--token or NEEDLE_CONSOLE_CLIENT_TOKEN)", file=sys.stderr)
        return 2
    try:
        os.nice(5)  # the display yields the CPU to the control loop on a shared machine
    except OSError:
        pass
    client = BackendClient(args.api_url, token)
    app = ConsoleApp(client, args.host, args.port)

    def _stop(*_):
        app.stop.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    print(f"console: viser on http://{args.host}:{app.port}/ (backend {args.api_url})", flush=True)
    app.run()
    client.close()
    return 0
