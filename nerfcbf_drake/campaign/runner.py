"""Runs a campaign's episodes on Ray (or in this process) and streams their rows to a store.

* An `EpisodeWorker` actor per worker keeps what is immutable per scene warm between
  episodes (`SceneCache`: the loaded scene, its mesh distance, and its meshes loaded into a
  VTK render engine that the station and the ground-truth predictor clone); every episode
  builds its diagram and runs through `episode.run_episode`, so an episode here is the
  same as one from `room1_teleop`, and no per-episode state outlives its episode.
* The driver keeps one episode in flight per actor and collects them with `ray.wait` as
  they finish (a tqdm bar shows episodes done, collisions so far and the ETA).
* An episode that raises is recorded `failed` with its error by the worker; one whose
  worker dies (crash, out of memory, a kill) or that runs past `timeout_s` is recorded
  `failed` by the driver, which kills the actor and starts a fresh one; the campaign goes
  on. An episode whose worker died runs again once on the fresh worker
  (`WORKER_DEATH_RETRIES`): its failed row stays in the journal and the rerun's row, the
  last, is its row in the table.
* Resume: episodes whose last row is ok are skipped, failed ones run again. Ctrl-C or
  SIGTERM stops the workers, the table is written for everything that finished, and the
  interrupt is raised on; a full disk stops the campaign the same way with an `OutputError`.
* At most one worker per episode left and per core (of this machine, or of the cluster at
  `--address`); a private Ray listens on the loopback interface only, and an `--address`
  where no cluster answers is a one-line error within 30 s.
* With predictor nerf, the driver makes sure each scene's map exists before any worker
  starts (`prepare_maps`), so workers load maps and never build them.
"""

import contextlib
import dataclasses
import json
import logging
import os
import signal
import socket
import sys
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Deque, Dict, Iterator, List, Optional, Tuple

from nerfcbf_drake.campaign.config import BASELINE_CONTROLLERS, CampaignConfig
from nerfcbf_drake.campaign.generator import EpisodeGenerator, EpisodeSpec, teleop_config
from nerfcbf_drake.campaign.results import ResultStore, episode_row, failed_row
from nerfcbf_drake.errors import (
    USAGE_EXIT_CODE,
    OutputError,
    Terminated,
    UserError,
    interrupt_signal,
    one_line,
)
from nerfcbf_drake.outputs import PathLike

if TYPE_CHECKING:
    from pydrake.geometry import RenderEngine

    from nerfcbf_drake.campaign.results import Row
    from nerfcbf_drake.scenes.scene import Scene

SETTINGS_FILE = "campaign.json"
EPISODES_DIR = "episodes"  # OUT/episodes/<id>/: an episode's log.csv and metrics.json.
# Settings that change which episodes exist or what they mean; the rest (workers, address,
# timeout, out) may change between a run and its resume.
IDENTITY_KEYS = (
    "scenes",
    "episodes",
    "robots",
    "predictors",
    "families",
    "controller",
    "seed",
    "episode_seconds",
    "start_margin",
    "start_radius",
    "speed",
    "run",
    "boxes",
)
BOX_VARIANTS = 64  # Scenes with boxes a worker keeps (one per (scene, family, repetition)).
TABLE_EVERY_S = 10.0  # Rewrite results.parquet at most this often while running.
RSS_KEY = "_worker_rss_mb"  # Set on a row by the worker, taken off by the driver.
POLL_S = 0.2  # ray.wait timeout: how often the driver checks for hung episodes.
# A worker's start (Ray process, imports, scenes) may take longer than one episode's timeout:
# measured > 8 s on this machine at load 24.
START_TIMEOUT_S = 600.0
# An episode whose worker process dies (killed from outside, out of memory, a crash) runs
# again on a fresh worker this many times in the same run; a hang (timeout) or an exception
# does not (either would most likely repeat).
WORKER_DEATH_RETRIES = 1
# Joining a Ray cluster (`--address`) gives up after this many seconds.
RAY_CONNECT_TIMEOUT_S = 25.0

log = logging.getLogger(__name__)
# (config, spec, scenes) -> the episode's row: `run_spec`, or a test's fault injector.
EpisodeFn = Callable[[CampaignConfig, EpisodeSpec, "SceneCache"], "Row"]


class _StaleMapOnce(logging.Filter):
    """Lets the first "map of an earlier version of this scene" warning of a worker through and
    drops the repeats: with boxes every episode loads the room's map for a changed scene."""

    def __init__(self):
        super().__init__()
        self.seen = False

    def filter(self, record):
        if "earlier version of this scene" not in record.getMessage():
            return True
        if self.seen:
            return False
        self.seen = True
        return True


_STALE_MAP_ONCE = _StaleMapOnce()


class SceneCache:
    """What a worker keeps per scene between episodes, loaded on first use: the `Scene`
    (its `MeshDistance` is cached with it, `collision.scene_distance`) and a render engine
    holding its meshes (`drake_render.make_scene_render_engine`). Both are immutable once
    built: an episode reads them and clones the engine, so nothing of one episode reaches
    the next.

    Args:
        scene_up: the scene files' up axis (`TeleopConfig.scene_up`).
    """

    def __init__(self, scene_up: str = "z") -> None:
        self.scene_up = scene_up
        self._scenes: Dict[str, "Scene"] = {}
        self._engines: Dict[str, "RenderEngine"] = {}
        # (path, boxes JSON) -> (scene, engine), oldest first.
        self._variants: OrderedDict[Tuple[str, str], Tuple["Scene", "RenderEngine"]] = OrderedDict()

    def scene(self, path: str) -> "Scene":
        """The loaded scene of `path` ('' for the shipped Room1)."""
        if path not in self._scenes:
            from nerfcbf_drake.scenes.scene import load_scene

            self._scenes[path] = load_scene(path or None, up=self.scene_up)
        return self._scenes[path]

    def render_engine(self, path: str) -> "RenderEngine":
        """The render engine holding the meshes of scene `path`."""
        if path not in self._engines:
            from nerfcbf_drake.sensing.drake_render import make_scene_render_engine

            self._engines[path] = make_scene_render_engine(self.scene(path))
        return self._engines[path]

    def with_boxes(self, path: str, boxes: List[Dict[str, Any]]) -> Tuple["Scene", "RenderEngine"]:
        """(scene, render engine) of scene `path` with `boxes` added ([{center, size, yaw,
        ...}, ...]): the scene copied with the boxes (`scenes.boxes.add_boxes`) and the room's
        engine cloned with the boxes registered into it (no mesh is loaded again). The last
        BOX_VARIANTS are kept: the plants and predictors of one (scene, family, repetition)
        meet the same boxes, within one round of the cells."""
        key = (
            path,
            json.dumps(
                [{k: b[k] for k in ("center", "size", "yaw")} for b in boxes], sort_keys=True
            ),
        )
        if key not in self._variants:
            from pydrake.geometry import GeometryId, PerceptionProperties

            from nerfcbf_drake.scenes.boxes import add_boxes

            room = self.scene(path)
            scene = add_boxes(room, json.loads(key[1]))
            engine = self.render_engine(path).Clone()
            for g in scene.geometries[len(room.geometries) :]:
                assert g.perception is not None  # A box is seen.
                engine.RegisterVisual(
                    GeometryId.get_new_id(),
                    g.shape,
                    PerceptionProperties(g.perception),
                    g.X_WG,
                    False,
                )
            self._variants[key] = (scene, engine)
            while len(self._variants) > BOX_VARIANTS:
                self._variants.popitem(last=False)
        self._variants.move_to_end(key)
        return self._variants[key]


def episode_dir(out_dir: PathLike, episode_id: int) -> Path:
    """Where episode `episode_id` of the campaign in `out_dir` keeps its log.csv and
    metrics.json (`CampaignConfig.episode_logs`)."""
    return Path(out_dir) / EPISODES_DIR / f"{int(episode_id):06d}"


def run_spec(config: CampaignConfig, spec: EpisodeSpec, scenes: SceneCache) -> "Row":
    """Runs one episode; returns its results row. `scenes` keeps what is immutable per scene.
    With `config.episode_logs` the episode also writes its log.csv and metrics.json
    (`episode_dir`)."""
    from nerfcbf_drake.sim.episode import run_episode

    start = time.perf_counter()
    if spec.boxes:
        scene, engine = scenes.with_boxes(spec.scene, spec.boxes)
        checkpoint_log = logging.getLogger("nerfcbf_drake.nerf.checkpoint")
        if _STALE_MAP_ONCE not in checkpoint_log.filters:
            checkpoint_log.addFilter(_STALE_MAP_ONCE)
    else:
        scene, engine = scenes.scene(spec.scene), scenes.render_engine(spec.scene)
    # Ctrl-C (or SIGTERM) in the episode raises on: it stops the campaign, not one episode.
    with deterministic_torch(config.controller in BASELINE_CONTROLLERS):
        out = str(episode_dir(config.out, spec.episode_id)) if config.episode_logs else ""
        metrics, systems = run_episode(
            teleop_config(config, spec, out), scene=scene, render_engine=engine
        )
    if not systems.logger.rows:
        raise RuntimeError("the episode logged no control steps")
    return episode_row(
        spec, config.controller, metrics, systems.logger.table(), time.perf_counter() - start
    )


@contextlib.contextmanager
def deterministic_torch(enabled: bool = True, threads: int = 1) -> Iterator[None]:
    """Within: torch on `threads` threads with deterministic algorithms, so an episode's float
    summation order does not depend on the process (Ray worker or driver) it runs in; the
    previous settings are restored after. The baselines optimise with torch, where the order
    decided whether NeRF-Navigation went through the wall. Off (a no-op) for the visual CBF,
    whose episodes must not change."""
    if not enabled:
        yield
        return
    import torch

    old_threads = torch.get_num_threads()
    old_deterministic = torch.are_deterministic_algorithms_enabled()
    old_warn = torch.is_deterministic_algorithms_warn_only_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.set_num_threads(old_threads)
        torch.use_deterministic_algorithms(old_deterministic, warn_only=old_warn)


def resident_mb() -> Optional[float]:
    """This process's resident memory in MB (Linux /proc), or None where unknown."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except (OSError, ValueError, IndexError):
        return None


class EpisodeWorker:
    """Runs episodes one at a time, keeping each scene's immutable parts (`SceneCache`)
    between them.

    Args:
        config: the campaign.
        episode_fn: (config, spec, scenes) -> row; `run_spec` unless a test injects faults.
    """

    def __init__(self, config: CampaignConfig, episode_fn: Optional[EpisodeFn] = None) -> None:
        from nerfcbf_drake import thread_budget

        self.config = config
        self.episode_fn = episode_fn or run_spec
        self.scenes = SceneCache(config.run.scene_up)
        # The cores are shared by the campaign's workers: each takes its share.
        thread_budget.use(thread_budget.budget_for(max(config.workers, 1)))

    def warm(self) -> int:
        """Loads the campaign's scenes and their meshes (and imports Drake) before the first
        episode."""
        if self.episode_fn is run_spec:
            import nerfcbf_drake.sim.episode  # noqa: F401 (Drake and the diagram code)

            for path in self.config.scenes or [""]:
                self.scenes.render_engine(path)
        return os.getpid()

    def run(self, spec_fields: Dict[str, Any], report_memory: bool = False) -> "Row":
        """The episode's row; with `report_memory`, plus this process's resident MB under
        RSS_KEY (the Ray driver takes it off and recycles a worker grown too big)."""
        spec = EpisodeSpec(**spec_fields)
        start = time.perf_counter()
        try:
            row = self.episode_fn(self.config, spec, self.scenes)
        except Exception as e:  # noqa: BLE001 (any fault of one episode is recorded)
            row = failed_row(
                spec,
                self.config.controller,
                f"{type(e).__name__}: {e}",
                time.perf_counter() - start,
            )
        return {**row, RSS_KEY: resident_mb()} if report_memory else row


def _settings(config):
    d = dataclasses.asdict(config)
    # A key at its "off" default is left out, so campaigns from before it existed resume.
    if not d["boxes"]:
        del d["boxes"]
    if not d["run"]["boxes"]:
        del d["run"]["boxes"]
    settings = {k: d[k] for k in IDENTITY_KEYS if k in d}
    if config.controller == "nerf-navigation":  # Only then does `nerf_nav` change episodes.
        settings["nerf_nav"] = d["nerf_nav"]
    return settings


def _changed_keys(old, new, default, prefix=""):
    """Dotted names of the settings that differ between `old` (a campaign.json) and `new`.

    A key that `old` lacks is no change when `new` holds its default there: a later version
    added that setting, and the old campaign ran with what is now its default. A key that
    `new` lacks (a setting since removed) is a change: what it did cannot be told."""
    changed = []
    for key in sorted(set(old) | set(new)):
        name = prefix + key
        if key not in old:
            if not (isinstance(default, dict) and key in default and new[key] == default[key]):
                changed.append(name)
        elif key not in new:
            changed.append(name)
        elif isinstance(old[key], dict) and isinstance(new[key], dict):
            changed += _changed_keys(
                old[key],
                new[key],
                default.get(key) if isinstance(default, dict) else None,
                name + ".",
            )
        elif old[key] != new[key]:
            changed.append(name)
    return changed


# Run settings added with a default other than what the versions before them did: a
# campaign.json that lacks one ran with this value.
_LEGACY_VALUES = {"cbf.search": "paper"}  # The paper's batches were the only search.


def _renamed_settings(old: dict, config: CampaignConfig) -> dict:
    """An older campaign.json in today's names: `dynamics` is `robots` (and `run.dynamics`
    `run.robot`), and a run setting now left to the robot (null cbf.d_c and cbf.beta, an
    empty rig, null limits) matches the value it held when that is what every robot of the
    campaign resolves it to. A setting whose default changed when it was added holds what
    the older version did (`_LEGACY_VALUES`), so resuming such a run asks for that value."""
    old = json.loads(json.dumps(old))
    if "dynamics" in old and "robots" not in old:
        old["robots"] = old.pop("dynamics")
    run = old.get("run")
    if not isinstance(run, dict):
        return old
    if "dynamics" in run and "robot" not in run:
        run["robot"] = run.pop("dynamics")
    for dotted, value in _LEGACY_VALUES.items():
        *parents, leaf = dotted.split(".")
        target: Any = run
        for parent in parents:
            target = target.get(parent) if isinstance(target, dict) else None
        if isinstance(target, dict) and leaf not in target:
            target[leaf] = value
    resolved = [
        json.loads(
            json.dumps(dataclasses.asdict(dataclasses.replace(config.run, robot=r).resolved()))
        )
        for r in config.robots
    ]
    now = json.loads(json.dumps(dataclasses.asdict(config.run)))
    left_to_robot: Tuple[Tuple[Optional[str], str], ...] = (
        ("cbf", "d_c"),
        ("cbf", "beta"),
        (None, "rig"),
        (None, "limits"),
    )
    for owner, key in left_to_robot:
        old_owner = run.get(owner) if owner else run
        new_value = (now[owner] if owner else now).get(key)
        if not isinstance(old_owner, dict) or key not in old_owner or new_value not in (None, ""):
            continue
        values = [(r[owner] if owner else r).get(key) for r in resolved]
        if all(v == old_owner[key] for v in values):
            old_owner[key] = new_value
    return old


def check_settings(config: CampaignConfig, out_dir: PathLike) -> None:
    """Writes campaign.json, or checks that a resumed campaign asks for the same episodes.

    An older campaign.json that lacks a setting added since resumes when the setting has its
    default value now (`_changed_keys`); any other difference is refused."""
    path = Path(out_dir) / SETTINGS_FILE
    settings = json.loads(json.dumps(_settings(config)))
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (ValueError, UnicodeDecodeError) as e:
            old = e
        if not isinstance(old, dict):
            raise UserError(
                f"{path} is not a campaign's settings file ({one_line(old)}); use another "
                "--out, or remove it to start the campaign in that directory afresh"
            )
        old = _renamed_settings(old, config)
        # Every setting's default, nerf_nav's included (_settings drops it for other controllers).
        default = json.loads(json.dumps(dataclasses.asdict(CampaignConfig())))
        changed = _changed_keys(
            {k: old[k] for k in IDENTITY_KEYS + ("nerf_nav",) if k in old}, settings, default
        )
        if changed:
            raise UserError(
                f"{out_dir} holds a campaign with other settings ({', '.join(changed)}"
                "); use another --out or the same settings to resume"
            )
        return
    tmp = path.with_name(f".{SETTINGS_FILE}.tmp")
    tmp.write_text(json.dumps(settings, indent=2, sort_keys=True))
    os.replace(tmp, path)


class _Progress:
    """tqdm bar: episodes done, collisions so far, failures; ETA from tqdm."""

    def __init__(self, total, enabled):
        self.bar = None
        self.collisions = 0
        self.failed = 0
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="ep", desc="campaign", smoothing=0.05)

    def update(self, row):
        self.collisions += bool(row.get("collided"))
        self.failed += row.get("status") != "ok"
        if self.bar is not None:
            self.bar.set_postfix(collisions=self.collisions, failed=self.failed, refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def ray_address(address: str) -> Optional[Tuple[str, int]]:
    """(host, port) of a Ray cluster address ("HOST:PORT", "[IPv6]:PORT", "ray://HOST:PORT"),
    or None for "auto" / "local", which Ray resolves itself.

    Raises:
        UserError: not of that form.
    """
    if address in ("auto", "local"):
        return None
    rest = address.split("://", 1)[1] if "://" in address else address
    host, sep, port = rest.rpartition(":")
    host = host[1:-1] if host.startswith("[") and host.endswith("]") else host
    if not (sep and host and port.isdigit() and 0 < int(port) < 65536):
        raise UserError(
            f"--address '{address}' is not HOST:PORT (a Ray cluster's GCS address, e.g. "
            "127.0.0.1:6379), 'auto' or ray://HOST:PORT"
        )
    return host, int(port)


def check_ray_address(address: str, timeout_s: float = 5.0) -> None:
    """Checks that something listens at a Ray cluster address before Ray is asked to join it
    (Ray retries a refused address for over a minute).

    Raises:
        UserError: the address is malformed, its host unknown, or nothing listens there.
    """
    target = ray_address(address)
    if target is None:
        return
    try:
        socket.create_connection(target, timeout=timeout_s).close()
    except OSError as e:
        reason = "timed out" if isinstance(e, socket.timeout) else (e.strerror or str(e))
        raise UserError(
            f"--address {address}: no Ray cluster there ({reason}); start one with "
            "`ray start --head --port=PORT` or leave --address out for a private local Ray"
        ) from None


@contextlib.contextmanager
def _exit_if_stuck(what: str, timeout_s: float) -> Iterator[None]:
    """Ends the process with one `error:` line and status 2 if the block runs past
    `timeout_s`: joining a Ray cluster that is not one hangs inside Ray's C++ client, where
    neither an exception nor a signal handler reaches it."""
    done = threading.Event()

    def watch():
        if not done.wait(timeout_s):
            print(f"error: {what}", file=sys.stderr, flush=True)
            os._exit(USAGE_EXIT_CODE)

    threading.Thread(target=watch, name="ray-connect-watchdog", daemon=True).start()
    try:
        yield
    finally:
        done.set()


@contextlib.contextmanager
def _loopback_only() -> Iterator[None]:
    """Within: Ray's node address is the loopback one, so a private Ray's servers (GCS,
    raylet, workers) listen on 127.0.0.1 only. Ray maps a node IP of 127.0.0.1 to the
    machine's address (and so every interface) unless its "cluster" mode is off, as on
    macOS and Windows; that switch is read when a node starts."""
    from ray._private import ray_constants

    previous = getattr(ray_constants, "ENABLE_RAY_CLUSTER", None)
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if previous is not None:
            ray_constants.ENABLE_RAY_CLUSTER = previous


def _init_ray(config, num_cpus=None):
    """Joins `config.address`, or starts a private local Ray (loopback only) with `num_cpus`
    CPUs. Returns True if this call started Ray (so the caller shuts it down).

    Ray installs its own SIGTERM handler (exit at once); the one in place before (SIGTERM
    stops the campaign like Ctrl-C, `errors.terminate_as_interrupt`) is put back.

    Raises:
        UserError: `config.address` is no Ray cluster (within RAY_CONNECT_TIMEOUT_S).
        Terminated: SIGTERM while Ray started.
    """
    import ray

    if ray.is_initialized():
        return False
    repo = str(Path(__file__).resolve().parents[2])
    # Workers import this checkout's package whatever their working directory.
    runtime_env = {
        "env_vars": {
            "PYTHONPATH": os.pathsep.join(
                [repo] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
            )
        }
    }
    main_thread = threading.current_thread() is threading.main_thread()
    sigterm = signal.getsignal(signal.SIGTERM) if main_thread else None
    try:
        if config.address:
            check_ray_address(config.address)
            with _exit_if_stuck(
                f"--address {config.address}: no Ray cluster answered within "
                f"{RAY_CONNECT_TIMEOUT_S:g} s (is it a Ray GCS port?)",
                RAY_CONNECT_TIMEOUT_S,
            ):
                ray.init(
                    address=config.address,
                    log_to_driver=False,
                    runtime_env=runtime_env,
                    logging_level=logging.WARNING,
                )
        else:
            with _loopback_only():
                ray.init(
                    num_cpus=max(num_cpus or config.workers, 1),
                    include_dashboard=False,
                    log_to_driver=False,
                    _node_ip_address="127.0.0.1",
                    runtime_env=runtime_env,
                    logging_level=logging.WARNING,
                )
    except SystemExit as e:  # Ray's own SIGTERM handler, while it started.
        if e.code == signal.SIGTERM:
            raise Terminated("SIGTERM while Ray started") from None
        raise
    except (ConnectionError, ValueError) as e:  # "auto" with no cluster, a bad address.
        raise UserError(f"--address {config.address}: {one_line(e)}") from None
    finally:
        if sigterm is not None:
            signal.signal(signal.SIGTERM, sigterm)
    return True


def map_sources(config: CampaignConfig, scenes: Optional[SceneCache] = None) -> dict:
    """{scene path: the map file a NeRF episode of `config` reads for it}: `run.map` if
    given, else the map shipped beside the scene, else the map cache's file (which
    `prepare_maps` builds when it is missing; `diagram.nerf_map_source`)."""
    from nerfcbf_drake.sim.diagram import nerf_map_source

    scenes = scenes or SceneCache(config.run.scene_up)
    return {
        path: nerf_map_source(scenes.scene(path), config.run.map, config.run.map_storage)
        for path in (list(config.scenes) or [""])
    }


def prepare_maps(config: CampaignConfig, progress: bool = True) -> dict:
    """With predictor nerf: makes sure every scene of the campaign has its NeRF map before any
    worker starts, so workers only load maps and never build one (let alone several at once,
    each for minutes on the same cores). Per scene, once: `run.map` if given (checked against
    the scene), else the map shipped beside the scene, else the cached one, else one built here
    from an exploration scan out to `run.scan_radius` and cached (`nerf.ensure_map`, with its
    progress bars). Returns {scene path: where its map is}; {} without predictor nerf.

    Raises:
        RuntimeError: a built map could not be cached where the workers look for it.
    """
    if "nerf" not in config.predictors:
        return {}
    from nerfcbf_drake.sim.diagram import load_nerf_map

    scenes = SceneCache(config.run.scene_up)
    sources = map_sources(config, scenes)
    paths = list(sources)
    found = {}
    for k, path in enumerate(paths, start=1):
        scene = scenes.scene(path)
        source = sources[path]
        if progress:
            state = "building it" if not source.is_file() else "found"
            print(
                f"NeRF map {k}/{len(paths)}, scene '{scene.name}': {source} ({state})", flush=True
            )
        start = time.perf_counter()
        load_nerf_map(scene, config.run.map, config.run.scan_radius, config.run.map_storage)
        if not source.is_file():
            raise RuntimeError(
                f"the NeRF map built for scene '{scene.name}' could not be "
                f"cached at {source} (see the warnings); pass it as the map "
                "file (run.map, --map) or set a writable cache directory"
            )
        if progress:
            print(
                f"NeRF map {k}/{len(paths)}, scene '{scene.name}': ready "
                f"({time.perf_counter() - start:.1f} s)",
                flush=True,
            )
        found[path] = str(source)
    return found


def run_campaign(
    config: CampaignConfig, progress: bool = True, episode_fn: Optional[EpisodeFn] = None
) -> ResultStore:
    """Runs (or resumes) a campaign; returns the `ResultStore` of its directory.

    Args:
        config: a validated campaign.
        progress: show a tqdm bar.
        episode_fn: replaces `run_spec` in the workers (tests inject faults with it).
    """
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    check_settings(config, out)
    store = ResultStore(out)
    generator = EpisodeGenerator(config)
    done = store.finished()
    todo = deque(i for i in range(config.episodes) if i not in done)
    bar = _Progress(len(todo), progress)
    last_table = time.monotonic()

    def record(row, final=True):
        """Journals a row; `final` False: a failure whose episode runs again (no bar tick)."""
        nonlocal last_table
        store.add(row)
        if final:
            bar.update(row)
        if time.monotonic() - last_table > TABLE_EVERY_S:
            store.write_table()
            last_table = time.monotonic()

    full_disk = None
    try:
        if todo and config.workers and config.address:
            check_ray_address(config.address)  # Before minutes of map builds.
        if todo:
            prepare_maps(config, progress)  # Before any worker: workers never build maps.
        if config.workers == 0:
            worker = EpisodeWorker(config, episode_fn)
            worker.warm()
            while todo:
                row = worker.run(dataclasses.asdict(generator.spec(todo.popleft())))
                record(row)
        elif todo:
            _run_on_ray(config, generator, todo, record, episode_fn)
    except OutputError as e:  # A full disk: stop, what is journaled stays.
        full_disk = e
        raise
    except KeyboardInterrupt as e:
        log.warning(
            "interrupted by %s: the table keeps the %d episodes that finished",
            interrupt_signal(e),
            len(store.rows),
        )
        raise
    finally:
        bar.close()
        try:
            store.write_table()
        except OutputError:
            if full_disk is None:
                raise
        finally:
            store.close()
    return store


def worker_count(config: CampaignConfig, episodes: int, cores: int) -> int:
    """How many Ray workers a campaign starts: `config.workers`, but no more than the
    `episodes` left to run or the `cores` there are (more would only wait or share them)."""
    count = max(1, min(config.workers, episodes, cores))
    if count < config.workers:
        log.warning(
            "--workers %d: starting %d (%d episodes to run, %d cores%s)",
            config.workers,
            count,
            episodes,
            cores,
            " in the cluster" if config.address else "",
        )
    return count


def local_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # Not Linux.
        return os.cpu_count() or 1


def _run_on_ray(
    config: CampaignConfig,
    generator: EpisodeGenerator,
    todo: Deque[int],
    record: Callable[..., None],
    episode_fn: Optional[EpisodeFn],
) -> None:
    """Runs the `todo` episodes on Ray workers, one in flight per worker, passing each row to
    `record(row, final=True)` (the module docstring: retries, timeouts, recycling)."""
    import ray

    if config.address:
        started_ray = _init_ray(config)
        cores = int(ray.cluster_resources().get("CPU", config.workers))
        workers = worker_count(config, len(todo), cores)
    else:
        workers = worker_count(config, len(todo), local_cores())
        started_ray = _init_ray(config, num_cpus=workers)
    pool = _RayWorkers(config, workers, episode_fn)
    try:
        for slot in range(workers):
            pool.start(slot)
        while todo or pool.inflight:
            pool.submit(generator, todo)
            waiting = list(pool.inflight) + list(pool.starting)
            if not waiting:
                break
            ready, _ = ray.wait(waiting, num_returns=1, timeout=POLL_S)
            for ref in ready:
                pool.collect(ref, todo, record)
            pool.check_timeouts(record)
    finally:
        pool.kill_all()
        if started_ray:
            ray.shutdown()


class _RayWorkers:
    """The driver's view of its Ray workers: an `EpisodeWorker` actor per slot, the slots
    starting, idle or running an episode, and each episode's worker deaths."""

    def __init__(
        self, config: CampaignConfig, workers: int, episode_fn: Optional[EpisodeFn]
    ) -> None:
        import ray

        self.config = config
        self.episode_fn = episode_fn
        self.remote_worker = ray.remote(num_cpus=1, max_restarts=0)(EpisodeWorker)
        self.slots: List[Any] = [None] * workers  # Actor per slot.
        self.starting: Dict[Any, Tuple[int, float]] = {}  # warm() ref -> (slot, started at).
        self.idle: Deque[int] = deque()
        # run() ref -> (slot, spec, submitted at).
        self.inflight: Dict[Any, Tuple[int, EpisodeSpec, float]] = {}
        self.runs = [0] * workers  # Episodes the slot's current actor has finished.
        self.deaths: Dict[int, int] = {}  # episode id -> how often its worker died under it.

    def start(self, slot: int) -> None:
        """A fresh actor in `slot`, warming up."""
        self.slots[slot] = self.remote_worker.remote(self.config, self.episode_fn)
        self.runs[slot] = 0
        self.starting[self.slots[slot].warm.remote()] = (slot, time.monotonic())

    def replace(self, slot: int) -> None:
        """Kills the actor in `slot` and starts a fresh one."""
        import ray

        ray.kill(self.slots[slot], no_restart=True)
        self.start(slot)

    def submit(self, generator: EpisodeGenerator, todo: Deque[int]) -> None:
        """Hands the next episodes of `todo` to the idle slots."""
        while self.idle and todo:
            slot = self.idle.popleft()
            spec = generator.spec(todo.popleft())
            ref = self.slots[slot].run.remote(dataclasses.asdict(spec), report_memory=True)
            self.inflight[ref] = (slot, spec, time.monotonic())

    def collect(self, ref: Any, todo: Deque[int], record: Callable[..., None]) -> None:
        """Takes in a finished ref: a warmed-up slot turns idle; an episode's row is recorded
        (its worker recycled when it ran its share or grew too big); an episode whose worker
        died is recorded failed and, the first time, queued again."""
        import ray
        from ray.exceptions import RayError

        config = self.config
        if ref in self.starting:
            slot, _ = self.starting.pop(ref)
            try:
                ray.get(ref)
                self.idle.append(slot)
            except RayError as e:
                raise RuntimeError(f"a campaign worker failed to start: {e}") from None
            return
        slot, spec, submitted = self.inflight.pop(ref)
        try:
            row = ray.get(ref)
            rss = row.pop(RSS_KEY, None)
            self.runs[slot] += 1
            if (config.worker_episodes and self.runs[slot] >= config.worker_episodes) or (
                config.worker_memory_mb and rss is not None and rss > config.worker_memory_mb
            ):
                self.replace(slot)  # A fresh process: frees what Drake kept alive.
            else:
                self.idle.append(slot)
        # Any Ray failure of this episode (actor died, out of memory, task error) fails the
        # episode, not the campaign.
        except RayError as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            i = spec.episode_id
            self.deaths[i] = self.deaths.get(i, 0) + 1
            retry = self.deaths[i] <= WORKER_DEATH_RETRIES
            row = failed_row(
                spec,
                config.controller,
                f"worker died: {type(e).__name__}: {first}"
                + (" (run again)" if retry else f" (on {self.deaths[i]} tries)"),
                time.monotonic() - submitted,
            )
            self.replace(slot)
            if retry:  # Journaled as failed, then redone on a fresh worker.
                record(row, final=False)
                todo.append(i)
                return
        record(row)

    def check_timeouts(self, record: Callable[..., None]) -> None:
        """Fails the campaign on a worker that does not start; records an episode running past
        the timeout as failed and replaces its worker."""
        config = self.config
        now = time.monotonic()
        start_limit = max(config.timeout_s, START_TIMEOUT_S)
        for _slot, since in self.starting.values():
            if now - since > start_limit:
                raise RuntimeError(f"a campaign worker did not start within {start_limit:g} s")
        for ref, (slot, spec, submitted) in list(self.inflight.items()):
            if now - submitted > config.timeout_s:
                del self.inflight[ref]
                self.replace(slot)  # Killing the actor ends the hung task (and its process).
                record(
                    failed_row(
                        spec,
                        config.controller,
                        f"timeout: still running after {config.timeout_s:g} s",
                        now - submitted,
                    )
                )

    def kill_all(self) -> None:
        """Kills every actor."""
        import ray

        for actor in self.slots:
            if actor is not None:
                ray.kill(actor, no_restart=True)
