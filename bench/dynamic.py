"""High-dynamic flagging in detect: pedestrian recall, static false flags, IoU_PC with and without.

For each scenario folder (``chamelion simulate`` output): run the flagger alone over session B
(with the scenario's prior map, as detect does) and count, against the simulator's labels, the
share of pedestrian points (251 on a pedestrian agent), vehicle points (251 on a vehicle agent;
told apart by re-casting session B, which gives each point its agent) and static points (0) and
new-object points (1) that it flags; then, with ``--detect``, run ``chamelion detect`` (the default
method) with and without ``--no-dynamic`` and score both. The flagger's seconds per scan are its
own (segmentation and tracking), measured in the same process.

    .venv/bin/python bench/dynamic.py out/p2/s201 out/p2/s202 ... [--lookahead 10] [--detect]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from chamelion_cli.detect.config import DetectConfig, DynamicConfig
from chamelion_cli.detect.dynamic import DynamicFlagger
from chamelion_cli.io.pcd import read_pcd
from chamelion_cli.io.session import open_session


def agent_kinds(sc: Path) -> dict[int, np.ndarray]:
    """Per scan of session B: 1 on pedestrians' points, 2 on vehicles', 0 elsewhere."""
    from chamelion_cli.sim.scenario import build_scenario, simulate_session

    meta = json.loads((sc / "scenario.json").read_text())
    scen = build_scenario(
        scene=meta["scene"],
        sensor=meta["sensor"]["name"],
        seed=meta["seed"],
        frames=meta["frames"]["a"],
        frames_b=meta["frames"]["b"],
        size=meta["size"],
    )
    kinds = {a["id"]: (2 if a["kind"] == "vehicle" else 1) for a in meta["agents"]["b"]}
    out = {}
    for fr in simulate_session(scen, "b"):
        k = np.zeros(len(fr.instance), np.int8)
        for inst, kind in kinds.items():
            k[fr.instance == inst] = kind
        out[fr.index] = k
    return out


def flag_counts(sc: Path, lookahead: int) -> dict[str, float]:
    cfg = DetectConfig(lookahead=lookahead)
    prior = read_pcd(sc / "prior_map.pcd")
    flagger = DynamicFlagger(DynamicConfig(), lookahead, cfg.min_range, cfg.max_range, prior.points)
    kinds = agent_kinds(sc)
    n = dict.fromkeys(("ped", "ped_f", "veh", "veh_f", "static", "static_f", "new", "new_f"), 0)
    seconds = []

    def count(f) -> None:
        lab = np.asarray(f.scan.fields["label"]).reshape(-1)
        kind = kinds[f.scan.index]
        assert len(kind) == len(lab), "re-cast session B differs from the bag"
        m = f.moving
        for key, sel in (
            ("ped", (lab == 251) & (kind == 1)),
            ("veh", (lab == 251) & (kind == 2)),
            ("static", lab == 0),
            ("new", lab == 1),
        ):
            n[key] += int(sel.sum())
            n[key + "_f"] += int((sel & m).sum())
        seconds.append(f.seconds)

    session = open_session(sc / "session_b")
    try:
        for scan in session:
            for f in flagger.push(scan):
                count(f)
        for f in flagger.finish():
            count(f)
    finally:
        session.close()

    def share(k: str) -> float:
        return n[k + "_f"] / n[k] if n[k] else float("nan")

    return {
        "pedestrian_recall": share("ped"),
        "pedestrian_points": n["ped"],
        "vehicle_recall": share("veh"),
        "vehicle_points": n["veh"],
        "static_flagged": share("static"),
        "new_flagged": share("new"),
        "ms_per_scan": 1000 * float(np.mean(seconds)),
    }


def detect_scores(sc: Path, lookahead: int) -> dict[str, float]:
    out = {}
    exe = str(Path(sys.executable).parent / "chamelion")
    for mode, extra in (("on", ["--dynamic", "--lookahead", str(lookahead)]), ("off", ["--no-dynamic"])):
        rd = sc.parent / f"{sc.name}.run_{mode}"
        args = ["detect", str(sc / "session_b"), "--map", str(sc / "prior_map.pcd"), "-o", str(rd)]
        subprocess.run([exe, *args, "--force", "-q", *extra], check=True)
        subprocess.run(
            [exe, "score", str(rd), "--session", str(sc / "session_b"), "--map", str(sc / "prior_map.pcd")],
            check=True,
            capture_output=True,
        )
        score = json.loads((rd / "score.json").read_text())
        out[f"iou_{mode}"] = score["scan"]["iou"]
        out[f"map_f1_{mode}"] = score["map"]["f1"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenarios", nargs="+", type=Path)
    ap.add_argument("--lookahead", type=int, default=DetectConfig.lookahead)
    ap.add_argument("--detect", action="store_true", help="also detect with and without the flagging")
    args = ap.parse_args()
    for sc in args.scenarios:
        row = {"scenario": str(sc), "lookahead": args.lookahead, **flag_counts(sc, args.lookahead)}
        if args.detect:
            row.update(detect_scores(sc, args.lookahead))
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}), flush=True)


if __name__ == "__main__":
    main()
