"""Fixed-seed fingerprint of every named training configuration, to prove a refactoring changed
no number: each configuration trains 2 iterations at N = 8 on the CPU through ``racon train``
(ASE's steering stage ``--init-from`` the ``ase-llc`` run just made), and the script records a
SHA-256 of every tensor of the final full checkpoint (weights, normalisers, optimiser moments,
environment state, generators, replay) and every logged statistic except timings.

    python kernels/train_fingerprint.py --out /tmp/fp_before.json
    python kernels/train_fingerprint.py --out /tmp/fp_after.json --compare /tmp/fp_before.json

``--compare`` prints each entry that differs (configuration, checkpoint key or statistic) and
exits with status 1 if any does. The command line is the interface it drives, so the script
runs unchanged before and after a redesign of the code beneath it. Torch runs on one thread:
a reduction split over another number of threads rounds differently.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

CONFIGS = ("racon", "racon-fixed-retriever", "racon-no-ragail", "amp", "drecon", "ase-llc", "ase")
TIMING_PREFIXES = ("perf/",)
"""Statistics that measure wall time, not numbers of the run: left out of the fingerprint."""


def _leaves(x, path: str):
    """(dotted path, leaf) of every leaf of a checkpoint's nested dicts and lists."""
    if isinstance(x, dict):
        for k in sorted(x, key=str):
            yield from _leaves(x[k], f"{path}.{k}" if path else str(k))
    elif isinstance(x, list | tuple):
        for i, v in enumerate(x):
            yield from _leaves(v, f"{path}[{i}]")
    else:
        yield path, x


def _digest(value) -> str:
    import torch

    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous().reshape(-1)
        h = hashlib.sha256(f"{value.dtype}{tuple(value.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        return h.hexdigest()[:16]
    return hashlib.sha256(repr(value).encode()).hexdigest()[:16]


def fingerprint(run_dir: Path) -> dict[str, str | float]:
    """{``ckpt:<key>``: digest, ``stat:<iteration>:<name>``: value} of one run folder."""
    import torch

    ckpt = torch.load(run_dir / "model_last.pt", map_location="cpu", weights_only=True)
    out: dict[str, str | float] = {f"ckpt:{k}": _digest(v) for k, v in _leaves(ckpt, "")}
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        row = json.loads(line)
        it = row.pop("iteration")
        for k, v in row.items():
            if k != "device" and not k.startswith(TIMING_PREFIXES):
                out[f"stat:{it}:{k}"] = v
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="JSON file of the fingerprints")
    p.add_argument("--compare", help="an earlier --out file: report every entry that differs")
    p.add_argument("--configs", nargs="+", default=CONFIGS, choices=CONFIGS, help="configurations (default: all)")
    p.add_argument("--num-envs", type=int, default=8)
    p.add_argument("--iterations", type=int, default=2)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from racon_warp.cli.main import main as racon

    result, times = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.configs:
            run = Path(tmp) / name
            argv = [
                "train",
                "--config",
                name,
                "--num-envs",
                str(args.num_envs),
                "--iterations",
                str(args.iterations),
                "--out",
                str(run),
                "--quiet",
            ]
            if name == "ase":
                if not (Path(tmp) / "ase-llc" / "model_last.pt").exists():
                    racon(
                        [
                            "train",
                            "--config",
                            "ase-llc",
                            "--num-envs",
                            str(args.num_envs),
                            "--iterations",
                            str(args.iterations),
                            "--out",
                            str(Path(tmp) / "ase-llc"),
                            "--quiet",
                        ]
                    )
                argv += ["--init-from", str(Path(tmp) / "ase-llc")]
            t0 = time.perf_counter()
            if racon(argv) != 0:
                print(f"racon {' '.join(argv)} failed", file=sys.stderr)
                return 2
            times[name] = time.perf_counter() - t0
            result[name] = fingerprint(run)
            print(f"{name}: {len(result[name])} entries, {times[name]:.1f} s", flush=True)
    Path(args.out).write_text(json.dumps(result, indent=1, sort_keys=True))
    if not args.compare:
        return 0
    before = json.loads(Path(args.compare).read_text())
    differ = 0
    for name in args.configs:
        a, b = before.get(name, {}), result[name]
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                differ += 1
                print(f"DIFFERS {name} {key}: {a.get(key)} -> {b.get(key)}")
    print("bit-identical" if not differ else f"{differ} entries differ")
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main())
