"""The viser server: one ``GameSession`` per browser tab, one shared agent and trainer.

Binds 127.0.0.1 unless told otherwise (viser's own default is 0.0.0.0) and refuses
a taken port with one clear error instead of viser's silent move to the next one.
The page is viser's bundled client, served from the installed package: no network
is needed.
"""

from __future__ import annotations

import errno
import socket
import threading
from pathlib import Path
from typing import Any

from jenga_viz.app import players
from jenga_viz.app.backends import PHYSICS
from jenga_viz.app.config import AppConfig
from jenga_viz.app.engine import physics_available
from jenga_viz.app.session import GameSession
from jenga_viz.app.training import TrainerService, TrainingState

__all__ = ["AppConfig", "JengaApp", "free_port", "check_port_free", "start_on_free_port", "PORT_IN_USE",
           "PortInUseError"]


def free_port(host: str = "127.0.0.1") -> int:
    """A port the OS says is free on ``host`` right now (for tests and benchmarks)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


#: The words every "port taken" refusal contains (a caller that started the server in another
#: process, and so cannot see the exception's type, retries on them).
PORT_IN_USE = "is already in use"


class PortInUseError(ValueError):
    """The port asked for is taken: another server, or another program's connection, holds it."""


def check_port_free(host: str, port: int) -> None:
    """``ValueError`` when ``host:port`` cannot be bound (taken, or not an address of this machine)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise ValueError(f"--host {host!r} is not an address this machine can listen on ({exc.strerror})") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise PortInUseError(f"port {port} on {host} {PORT_IN_USE}: stop the other server "
                                 f"or pass --port with a free port") from None
            raise ValueError(f"cannot listen on {host}:{port}: {exc.strerror}") from None


class JengaApp:
    """The running web app. ``start()`` opens the server; ``stop()`` closes everything."""

    def __init__(self, config: AppConfig) -> None:
        config.validate()
        self.config = config
        self.agents = players.AgentSlot()  # the solo agents (best and latest) and the versus one
        self.trainer: TrainerService | None = None
        self.server = None
        self.sessions: dict[int, GameSession] = {}
        self._lock = threading.Lock()
        self._physics_holders: set[int] = set()
        self._gone: set[int] = set()  # tabs that disconnected before their session was registered
        self._connecting: set[int] = set()  # tabs whose game is being built
        #: Tabs that went away while their game was being built (each closed once it was).
        self.closed_while_building = 0
        self._physics_missing = physics_available()
        self._load_start_agent()

    # agent --------------------------------------------------------------------------
    def _load_start_agent(self) -> None:
        """``--checkpoint`` must load (else ValueError, exit 2); the shipped default may be absent."""
        if self.config.checkpoint is not None:
            path = Path(self.config.checkpoint)
            if not path.is_file():
                raise ValueError(f"--checkpoint {path}: " + ("is a folder: name a checkpoint file in it" if path.is_dir() else "no such file"))
            # A checkpoint for another height is refused here, at start-up (one line, exit 2).
            self.agents.load(path, source=path.name, levels=self.config.levels)
            return
        default = players.default_checkpoint(self.config.levels)
        if default is not None:
            try:
                self.agents.load(default, source=f"shipped {default.name}", levels=self.config.levels,
                                 shipped=True)
            except ValueError as exc:
                print(f"jenga-viz serve: warning: shipped checkpoint not loaded ({exc}); "
                      "the agent plays random legal moves")

    def new_checkpoint(self, path: Path, metadata: dict | None = None) -> None:
        """A checkpoint appeared (from the trainer): it becomes the latest, and the agent the page
        plays if it validates better than the best so far; a damaged one is refused with a reason."""
        try:
            levels = self.trainer.levels if self.trainer is not None else self.config.levels
            self.agents.offer(path, source=f"trainer ({Path(path).name})", levels=levels)
            why = ""
        except Exception as exc:  # a damaged file must never take the app down
            why = f"{Path(path).name} could not be loaded ({exc}); keeping {self.agents.get().label}."
        self._each_session(lambda s: s.agent_changed(why))

    def _each_session(self, call) -> None:
        for s in self.live_sessions():
            try:
                call(s)
            except Exception:  # one dead tab must not stop the others hearing of it
                pass

    # the trainer's listener, and what sessions ask of it ----------------------------------
    def training_changed(self, state: TrainingState) -> None:
        self._each_session(lambda s: s.show_training(state))

    def training_checkpoint(self, path: Path, metadata: dict[str, Any]) -> None:
        self.new_checkpoint(path, metadata)

    def training_warning(self, message: str) -> None:
        """A write failed (full disk, read-only folder): training goes on; every tab is told."""
        self._each_session(lambda s: s.notify("Training: a write failed", f"{message[0].upper()}{message[1:]}.",
                                              "yellow", 10))

    def training_state(self) -> TrainingState | None:
        return None if self.trainer is None else self.trainer.state()

    def set_training_paused(self, paused: bool) -> None:
        if self.trainer is not None:
            self.trainer.set_paused(paused)

    def start_training(self, physics: str, levels: int) -> str | None:
        """The page's Start training: the server's one trainer, from scratch, at ``levels`` on
        ``physics``, as ``--train`` starts it. ``None`` when it started; else why not, and nothing
        changed (one trainer per server; pybullet needs pybullet)."""
        if physics == PHYSICS and self._physics_missing is not None:
            return f"pybullet is not available here ({self._physics_missing}): train on the rules"
        with self._lock:
            if self.trainer is not None:
                return (f"a trainer already runs on this server ({self.trainer.physics}, {self.trainer.levels} levels): "
                        "pause or resume it below")
            try:
                self.trainer = self._make_trainer(levels, physics, resume=None)
            except ValueError as exc:  # e.g. a --train-dir that cannot be written
                return str(exc)
        self.trainer.start()
        self.training_changed(self.trainer.state())
        return None

    def _make_trainer(self, levels: int, physics: str, resume: Path | None) -> TrainerService:
        trainer = TrainerService(levels, self.config.train_dir, resume, physics=physics,
                                 **dict(self.config.train_options))
        trainer.add_listener(self)
        return trainer

    # sessions -----------------------------------------------------------------------
    def live_sessions(self) -> list[GameSession]:
        with self._lock:
            return list(self.sessions.values())

    def acquire_physics(self, session: GameSession) -> str | None:
        """Take a physics slot for ``session``; ``None`` on success, else why not."""
        if self._physics_missing is not None:
            return f"Pybullet games are not available: {self._physics_missing}."
        with self._lock:
            cid = session.client.client_id
            if cid in self._physics_holders:
                return None
            if len(self._physics_holders) >= self.config.physics_cap:
                return (f"This server already runs {self.config.physics_cap} physics games "
                        f"(the cap, one per core's worth of work).")
            self._physics_holders.add(cid)
            return None

    def release_physics(self, session: GameSession) -> None:
        self.release_physics_id(session.client.client_id)

    def release_physics_id(self, client_id: int) -> None:
        with self._lock:
            self._physics_holders.discard(client_id)

    @property
    def physics_games(self) -> int:
        with self._lock:
            return len(self._physics_holders)

    @property
    def connecting(self) -> int:
        """How many tabs' games are being built right now."""
        with self._lock:
            return len(self._connecting)

    def _on_connect(self, client) -> None:
        cid = client.client_id
        with self._lock:
            self._connecting.add(cid)
        try:
            session = GameSession(client, self)
        except Exception as exc:  # one tab failing to start must not take the server down
            self.release_physics_id(cid)
            with self._lock:
                self._gone.discard(cid)
                self._connecting.discard(cid)
            client.add_notification("This tab could not start a game", f"{type(exc).__name__}: {exc}. "
                                    "Reload the page to try again.", color="red")
            raise
        with self._lock:
            # viser runs connect and disconnect as separate jobs: the tab may have gone while
            # its game was being built (a physics start takes a while). Then nobody else
            # would ever close this session, its physics slot or its process.
            gone = cid in self._gone
            self._gone.discard(cid)
            if not gone:
                self.sessions[cid] = session
        if gone:
            session.close()
        with self._lock:
            self._connecting.discard(cid)
            self.closed_while_building += gone

    def _on_disconnect(self, client) -> None:
        with self._lock:
            session = self.sessions.pop(client.client_id, None)
            if session is None:  # still connecting: _on_connect closes it when it is built
                self._gone.add(client.client_id)
        if session is not None:
            session.close()

    # lifecycle ----------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = self.config.host
        shown = "localhost" if host in ("0.0.0.0", "::") else (f"[{host}]" if ":" in host else host)
        return f"http://{shown}:{self.config.port}"

    def start(self) -> "JengaApp":
        import viser

        check_port_free(self.config.host, self.config.port)
        if self.config.train:
            self.trainer = self._make_trainer(self.config.levels, self.config.train_physics, self.config.checkpoint)
        from jenga_viz.app import client_errors

        client_errors.install()  # a hostile page must not fill the log with viser's tracebacks
        server = viser.ViserServer(host=self.config.host, port=self.config.port, label="jenga-viz", verbose=False)
        if server.get_port() != self.config.port:  # viser moved to another port after all
            server.stop()
            raise PortInUseError(f"port {self.config.port} on {self.config.host} {PORT_IN_USE}: "
                             "pass --port with a free port")
        self.server = server
        server.gui.configure_theme(control_width="medium", show_share_button=False, dark_mode=False,
                                   brand_color=(181, 101, 29))
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.35, -0.42, 0.3)
        server.initial_camera.look_at = (0.0, 0.0, 0.12)
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        if self.config.physics == PHYSICS and self._physics_missing is None and self.config.physics_cap > 0:
            from jenga_viz.app.physics_process import warm_up

            warm_up()  # the first tab's game then costs a fork, not a pybullet import
        if self.trainer is not None:
            self.trainer.start()
        return self

    def stop(self) -> None:
        if self.trainer is not None:
            self.trainer.stop()
        for s in self.live_sessions():
            s.close()
        if self.server is not None:
            self.server.stop()
            self.server = None


def start_on_free_port(attempts: int = 5, **config: Any) -> JengaApp:
    """A started :class:`JengaApp` on a free loopback port (tests and benchmarks).

    :func:`free_port` only says a port was free a moment ago; another program's connection
    can take it before the server binds. Then another port is tried, ``attempts`` times.
    """
    for _ in range(attempts - 1):
        app = JengaApp(AppConfig(port=free_port(), **config))
        try:
            return app.start()
        except PortInUseError:
            app.stop()
    return JengaApp(AppConfig(port=free_port(), **config)).start()
