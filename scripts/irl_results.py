"""Reproduce the IRL results table: traces -> learn on mall -> evaluate on mall, lanes, crossing.

Runs the public CLI (``python -m crowdpilot.cli irl ...``) step by step, then writes
``docs/irl.md``'s results section (between the ``<!-- results -->`` markers) with the table
and the exact commands. Training seeds: 0..E-1; held-out seeds: 1000.. (disjoint).

Usage: python scripts/irl_results.py [--work DIR] [--episodes 4] [--eval-episodes 5]
       [--pedestrians 8] [--max-traces N] [--average 0.5] [--prior mean] [--features LIST]
       [--reuse-traces]

Defaults chosen on validation seeds 500-504 (mall, 40 runs; `irl evaluate --seed 500`), never
on the held-out 1000-1004: all traces of 4 training episodes instead of the first 200 of 2
(mean / max improvement 29.8 / 10.7 % -> 33-40 / 15-19 %), and iterate averaging over the
second half of the learner's steps, which makes the result depend less on the visiting order
(shuffling seeds 0 / 1: 36.2 / 17.0 % and 33.3 / 14.7 % with it, 42.1 / 20.4 % and
29.4 / 11.7 % without, radius 15), and the traces' average crowd as the static prior beyond
the sensing radius (`--prior mean`; the empty crowd before): 52.1 / 32.4 % and 52.1 / 31.5 %
(seeds 0 / 1), the learned path on the human's side of every obstacle in 93 % of the runs
instead of 80-82 %: the average crowd shows the lanes that form on either side of the kiosk,
which decide the side a pedestrian passes it on. The mall prior is a map of mall: on lanes
and crossing the same weights plan with the empty prior (`prior` in the evaluation JSON).

The default feature groups leave out ``turn``: a full MaxEnt fit on the mall traces drives both
turn weights to their lower bound (the pedestrians turn at least as often as the MaxEnt model
predicts without any turn cost), while the local learner leaves them small but positive, and
any positive turn weight makes A* pick the octile path with the fewest turns (an L-shape far
from the straight line the pedestrians walk). The choice was made on validation seeds 500-504,
not on the held-out seeds.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

from crowdpilot.files import write_json_atomic, write_text_atomic

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "irl.md"
BEGIN, END = "<!-- results -->", "<!-- /results -->"
FEATURES = "distance,density,flow,density_direction,obstacle,constant"


def run(cmd: list[str], log: list[str]) -> str:
    """Run one CLI command, log it, return its stdout."""
    shown = "crowdpilot " + " ".join(shlex.quote(c) for c in cmd)
    log.append(shown)
    print("$", shown, flush=True)
    t0 = time.perf_counter()
    out = subprocess.run(
        [sys.executable, "-m", "crowdpilot.cli", *cmd], check=True, capture_output=True, text=True
    )
    print(f"  ({time.perf_counter() - t0:.0f} s)", flush=True)
    return out.stdout


def main() -> int:
    """Run the pipeline and write docs/irl.md."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/irl")
    ap.add_argument("--episodes", type=int, default=4, help="training episodes (traces)")
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--pedestrians", type=int, default=8, help="per held-out episode (40 runs)")
    ap.add_argument("--max-traces", type=int, default=100_000, help="default: all traces")
    ap.add_argument("--average", type=float, default=0.5, help="`irl learn --average`")
    ap.add_argument("--prior", default="mean", choices=("empty", "mean"), help="`irl learn`")
    ap.add_argument("--eval-seed", type=int, default=1000)
    ap.add_argument("--features", default=FEATURES, help="feature groups for `irl learn`")
    ap.add_argument("--method", default="local", choices=("local", "maxent"), help="`irl learn`")
    ap.add_argument(
        "--reuse-traces", action="store_true", help="keep WORK/traces_mall if it exists"
    )
    args = ap.parse_args()
    work = Path(args.work)
    traces, runs = work / "traces_mall", work / "run_mall"
    log: list[str] = []
    trace_cmd = [
        "irl",
        "traces",
        "mall",
        "--model",
        "continuum",
        "--episodes",
        str(args.episodes),
        "--seed",
        "0",
        "--out",
        str(traces),
        "--quiet",
    ]
    if args.reuse_traces and (traces / "traces.npz").exists():
        log.append("crowdpilot " + " ".join(shlex.quote(c) for c in trace_cmd))
        print("reusing", traces, flush=True)
    else:
        run(trace_cmd, log)
    learned = json.loads(
        run(
            [
                "irl",
                "learn",
                "--traces",
                str(traces),
                "--out",
                str(runs),
                "--max-traces",
                str(args.max_traces),
                "--features",
                args.features,
                "--method",
                args.method,
                *(["--average", str(args.average)] if args.method == "local" else []),
                "--prior",
                args.prior,
            ],
            log,
        )
    )
    tables = {}
    for sc in ("mall", "lanes", "crossing"):
        out = run(
            [
                "irl",
                "evaluate",
                str(runs),
                "--scenario",
                sc,
                "--seed",
                str(args.eval_seed),
                "--episodes",
                str(args.eval_episodes),
                "--pedestrians",
                str(args.pedestrians),
                "--json",
                "--quiet",
            ],
            log,
        )
        tables[sc] = json.loads(out)
    run(
        [
            "irl",
            "render",
            str(runs),
            "--scenario",
            "mall",
            "--seed",
            str(args.eval_seed),
            "--index",
            "0",
            "--out",
            str(work / "mall_run0.png"),
        ],
        log,
    )
    rows = [
        "| scenario | runs | shortest mean | learned mean | shortest max | learned max | "
        "impr. mean | impr. max | p (mean) | p (max) | reached (S/L) | human's side (S/L) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for sc, t in tables.items():
        s, lr = t["shortest"], t["learned"]
        rows.append(
            f"| {sc} | {t['runs']} | {s['mean_diff']:.2f} ± {s['mean_diff_se']:.2f} | "
            f"{lr['mean_diff']:.2f} ± {lr['mean_diff_se']:.2f} | {s['max_diff']:.2f} ± "
            f"{s['max_diff_se']:.2f} | {lr['max_diff']:.2f} ± {lr['max_diff_se']:.2f} | "
            f"{t['improvement_mean_pct']:.1f}% | {t['improvement_max_pct']:.1f}% | "
            f"{t['p_value_mean']:.3g} | {t['p_value_max']:.3g} | "
            f"{s['reached']:.2f}/{lr['reached']:.2f} | "
            f"{s['same_side']:.2f}/{lr['same_side']:.2f} |"
        )
    weights = ", ".join(f"{k} {v:.3g}" for k, v in learned["weights"].items())
    body = "\n".join(
        [
            BEGIN,
            f"Measured by `python scripts/irl_results.py` ({time.strftime('%Y-%m-%d')}): "
            f"{learned['n_traces']} mall traces (seeds {learned['train_seeds']}), learning "
            f"{learned['learn_s']:.1f} s; held-out seeds {args.eval_seed}.."
            f"{args.eval_seed + args.eval_episodes - 1}, {args.pedestrians} pedestrians per "
            "episode. Differences in cells (mean ± s.e. over runs); p: two-sided Wilcoxon "
            "signed-rank test over paired runs; human's side: fraction of runs that pass every "
            "obstacle on the side the human passed it (`same_side`).",
            "",
            *rows,
            "",
            f"Learned weights: {weights}.",
            "",
            "Commands:",
            "",
            "```",
            *log,
            "```",
            END,
        ]
    )
    text = DOC.read_text() if DOC.exists() else f"# IRL\n\n{BEGIN}\n{END}\n"
    if BEGIN in text and END in text:
        pre, rest = text.split(BEGIN, 1)
        post = rest.split(END, 1)[1]
        text = pre + body + post
    else:
        text += "\n" + body + "\n"
    write_text_atomic(DOC, text)
    print("\n".join(rows))
    write_json_atomic(work / "tables.json", tables)
    return 0


if __name__ == "__main__":
    sys.exit(main())
