"""``racon play``, and what every play-like command shares (``racon export usd`` and ``video``
play a script too): the session set-up, the script, the progress bar and the common arguments.

Everything checkable (output path, script, checkpoint, databases) is checked before any
simulation starts, so bad input ends in one ``racon: error:`` line, exit status 2, and no
output file.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from ..constants import CONTROL_HZ
from ..errors import RaconError
from ..limits import MAX_SCRIPT_S
from .console import CompileNotice, LazyBar, add_command, device_name, positive_int, positive_int_up_to
from .inputs import check_played
from .signals import StopRequest

log = logging.getLogger(__name__)

MAX_FRAMES = int(MAX_SCRIPT_S.value * CONTROL_HZ)
"""Most control steps a play-like command records (``--frames``): an hour at 30 Hz, the longest
script (the recording keeps every step of every character)."""


def _progress(total: int, desc: str, enabled: bool):
    """A progress bar of ``total`` steps and its ``tick(i)``: started before the work it counts,
    it says while Warp compiles kernels (a :class:`CompileNotice`) until its first step shows it."""
    bar = LazyBar(total, desc, "step", enabled=enabled, notice=CompileNotice(enabled=enabled).start())
    return bar, (lambda i: bar.update(1))


def _open_session(args, script, record: bool = True, on_retrieval=None):
    """Checkpoint, databases and runner for a play-like command; raises before building
    anything when the checkpoint or a database is bad."""
    from ..learning.policy import load_policy
    from ..motion.registry import DatabaseRef
    from ..rollout.play import (
        PlaySession,
        load_play_databases,
        script_database_requests,
    )
    from ..sim.world import resolve_device

    resolve_device(args.device)
    policy = load_policy(args.checkpoint)  # read once; a run folder: its newest
    requested = [DatabaseRef.parse(v).check("--db: ") for v in args.db or []]
    loaded = [r.key for r in requested] if requested else policy.database_keys
    extra = load_play_databases(script_database_requests(script) if script is not None else [], loaded)
    runner = policy.open(args.num_envs, device=args.device, databases=requested or None, seed=args.seed)
    session = PlaySession(runner, extra_databases=extra, record=record, on_retrieval=on_retrieval)
    session.switch_database(session.database_names[0], announce=False)  # a deterministic start: the first database
    return session


def _load_script(path):
    from ..rollout.script import load_script

    return load_script(path) if path is not None else None


def _play_rollout(args, script, frames: int | None, what: str):
    """Play the script into a recording session, as ``racon play --headless`` does. Returns the
    session and the seconds the steps took (the world's build apart, as play reports it)."""
    from ..rollout.play import run_script

    steps = frames or script.num_steps()
    bar, tick = _progress(steps, what, not args.quiet)
    session = _open_session(args, script)
    t0 = time.perf_counter()
    run_script(session, script, steps, progress=tick)
    stepped_s = time.perf_counter() - t0
    bar.close()
    return session, stepped_s


def cmd_play(args) -> int:
    from ..export.viewer import check_viewer_available, run_viewer
    from ..fileio.files import atomic_write, check_output_file
    from ..fileio.marks import written_by_racon
    from ..rollout.play import retrieval_summary, run_script

    if args.log is not None:
        check_output_file(
            args.log, "retrieval log", suffixes=(".jsonl",), overwrite=args.overwrite, ours=written_by_racon
        )
    if args.headless and args.script is None:
        raise RaconError("--headless needs --script FILE (there is nobody to steer)")
    if args.headless and args.web:
        raise RaconError("--headless and --web exclude each other: --web serves the play in a browser")
    if not (args.headless or args.web):
        check_viewer_available()
    script = _load_script(args.script)
    if args.headless:
        steps = args.frames or script.num_steps()
        bar, tick = _progress(steps, "play", not args.quiet)
        session = _open_session(args, script, record=False)
        t0 = time.perf_counter()
        run_script(session, script, steps, progress=tick)
        stepped_s = time.perf_counter() - t0
        bar.close()
    else:
        with CompileNotice(enabled=not args.quiet):
            session = _open_session(args, script, record=False)
        t0 = time.perf_counter()
        # Ctrl-C or kill ends a play as closing the window does: the log and summary are still written
        with StopRequest() as stop:
            try:
                if args.web:
                    from ..export.web import run_web_viewer

                    run_web_viewer(
                        session, script, max_speed=args.max_speed, host=args.host, port=args.port,
                        num_steps=args.frames, should_stop=stop.is_set,
                    )  # fmt: skip
                else:
                    run_viewer(session, script, max_speed=args.max_speed, should_stop=stop.is_set)
            except KeyboardInterrupt:  # a second Ctrl-C: the frame in progress is abandoned, the rest still written
                stop.requested = stop.requested or "SIGINT"
        stepped_s = time.perf_counter() - t0
        if stop.requested is not None:
            log.info("%s: the play ends after %d steps", stop.requested, session.step_count)
    if args.log is not None:
        text = "".join(e.to_json() + "\n" for e in session.retrievals).encode()
        atomic_write(args.log, lambda f: f.write(text))
    summary = {
        "steps": session.step_count,
        "seconds": session.step_count / CONTROL_HZ,
        "wall_s": stepped_s,
        "num_envs": session.num_envs,
        "retrievals": retrieval_summary(session.retrievals),
        "databases": list(session.database_names),
        "log": str(args.log) if args.log else None,
    }
    if args.json:
        print(json.dumps(summary))
    else:
        per_db = ", ".join(f"{k} {v}" for k, v in summary["retrievals"].items()) or "none"
        characters = "1 character" if session.num_envs == 1 else f"{session.num_envs} characters"
        print(
            f"played {summary['steps']} steps ({summary['seconds']:.1f} s) x {characters} in {stepped_s:.1f} s; retrievals: {per_db}"
            + (f"; log {args.log}" if args.log else "")
        )
    return 0


SCRIPT_HELP = (
    'Script format (JSON): {"commands": [{"t": 0.0, "direction_deg": 0, "speed": 1.0}, {"t": 3.0, "db": "zombie.npz"},\n'
    '  {"t": 4.0, "direction_deg": 90, "speed": 1.2}], "duration_s": 6.0}\n'
    "t [s], direction_deg world frame (0 = +x), speed [m/s], db a database name or .npz path; values carry over."
)


def _add_play_command(
    sub,
    name: str,
    func,
    formatter,
    *,
    help: str,
    what: str,
    example: str,
    frames: str,
    out: str | None = None,
    need_script: bool = True,
):
    """Register a play-like command: its description is ``what``, the script format and
    ``racon EXAMPLE``; its arguments those every play-like command takes, ``--frames`` (counting
    ``frames``) and, for a kind of output file ``out``, ``--out``. Returns its parser."""
    p = add_command(
        sub, name, func, formatter, help=help, description=f"{what}\n\n{SCRIPT_HELP}\n\nExample: racon {example}"
    )
    p.set_defaults(precheck=check_played)
    p.add_argument("checkpoint", help="a model_*.pt from racon train, or its run folder (the newest)")
    p.add_argument(
        "--script",
        required=need_script,
        type=Path,
        help="play script (JSON, or YAML with PyYAML): timed commands and database switches",
    )
    p.add_argument(
        "--db",
        nargs="+",
        metavar="NAME_OR_NPZ",
        help="databases to load (default: the checkpoint's); characters start in the first",
    )
    p.add_argument("--num-envs", type=positive_int, default=1, help="characters played side by side")
    p.add_argument("--device", type=device_name, default="cpu", help="Warp/torch device")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the environments (the characters' start poses and clips)"
    )
    p.add_argument("--max-speed", type=float, default=4.0, help="speed of a full stick deflection [m/s]")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument(
        "--frames",
        type=positive_int_up_to(MAX_FRAMES, "an hour of control, MAX_SCRIPT_S"),
        help=f"{frames}, at most {MAX_FRAMES:,} (default: the script's duration)",
    )
    if out is not None:
        p.add_argument("--out", type=Path, required=True, help=f"output {out} (written atomically)")
        p.add_argument(
            "--overwrite",
            action="store_true",
            help="replace OUT even if racon did not write it (racon's own earlier output is replaced anyway)",
        )
    return p


def add_play_parser(sub, formatter) -> None:
    play = _add_play_command(
        sub, "play", cmd_play, formatter, need_script=False, frames="control steps to play (--web: then it ends; without a script it runs until Ctrl-C)",
        help="play a checkpoint: Newton's viewer (keyboard/gamepad) or a headless script",
        what="Play a trained checkpoint. In the viewer: arrows steer relative to the camera, +/- change the speed, "
        "0 stops, keys 1-9 switch the database (the loaded ones in order); a gamepad's left stick steers if one is "
        "attached. The retrieved reference is a translucent ghost; the colour says the database. With --headless a "
        "script drives the same loop and every retrieval is logged. With --web the same play is a web page (for a machine "
        "without a display: forward the port with ssh -L): drag the handle on the ground or the sliders to command, "
        "pick the database, arrows steer, PageUp/PageDown change the speed, 0 stops, 1-9 switch the database. "
        "In the viewer or the page, closing the window, Ctrl-C or kill PID ends the play after its frame; the summary "
        "and --log are written (a --headless play stopped by Ctrl-C writes neither).",
        example="play runs/racon/model_last.pt --headless --script examples/demo.json --log retrievals.jsonl",
    )  # fmt: skip
    play.add_argument("--headless", action="store_true", help="no window: the script drives the characters")
    play.add_argument(
        "--web",
        action="store_true",
        help="serve the play as a web page instead of a window (pip install -e '.[web]'): drag the command, pick the database, steer with the keys",
    )
    play.add_argument(
        "--host",
        default="127.0.0.1",
        help="--web: address to serve on (0.0.0.0: every interface; or keep it local and forward the port with ssh -L)",
    )
    play.add_argument("--port", type=positive_int, default=8080, help="--web: port to serve on")
    play.add_argument("--log", type=Path, help="write every retrieval as JSON lines (step, t, env, clip, database)")
    play.add_argument("--overwrite", action="store_true", help="replace the --log file even if racon did not write it")
    play.add_argument("--json", action="store_true", help="print one JSON summary")
