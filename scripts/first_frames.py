"""The first frames a policy saw in chosen episodes of a run, side by side, with their measured change and outcome.

Re-plans the episodes of a graded run and of an official-variant run from their options (the perturbation draws
depend on the episode, not on the policy), renders each chosen episode's first observation as the policy reads it
(upright, at the run's image size) and labels it with the measured change and, when a run folder is given, the
outcome its record holds. Used for docs/reproduce.md "Severity that means harm"::

    python scripts/first_frames.py --out docs/quick_camera_frames.png --camera image \\
        --graded runs/reproduce/quick/eval/table3/act/seed1/libero_object --group camera --levels 1,3,5 \\
        --official runs/reproduce/quick/eval/official/act/seed1/libero_plus_object --init-state 0
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np


def _records(folder: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (folder / "episodes.jsonl").read_text().splitlines() if line.strip()]


def _planned(folder: Path) -> dict[str, Any]:
    """The run's episode specs by variant, re-planned from its manifest's spec (policy aside)."""
    from tlcbench.bench.engine.episodes import RunSpec
    from tlcbench.bench.engine.registry import SUITES
    from tlcbench.policies.baselines import ZeroPolicy

    spec = json.loads((folder / "manifest.json").read_text())["spec"]
    fields = {k: v for k, v in spec.items() if k in RunSpec.__dataclass_fields__}
    fields["tasks"] = {part: tuple(ids) for part, ids in (fields.get("tasks") or {}).items()} or None
    fields["perturbations"] = tuple(tuple(c) for c in fields.get("perturbations", ()))
    fields["levels"] = tuple(fields.get("levels", (1, 2, 3, 4, 5)))
    if fields.get("categories") is not None:
        fields["categories"] = tuple(fields["categories"])
    run = RunSpec(**{**fields, "policy": "zero", "checkpoint": None})
    return {s.variant: s for s in run.expand(SUITES.get(run.suite), ZeroPolicy().identity)}


def _first_frame(spec: Any, camera: str) -> np.ndarray:
    from tlcbench.bench.engine.perturbing import episode_params, wrap
    from tlcbench.bench.engine.registry import SUITES

    suite = SUITES.get(spec.suite)
    env = suite.make_env(spec.suite, spec.task_id, image_size=spec.image_size)
    try:
        names = spec.perturbation.parts
        wrapped = wrap(env, names, episode_params(spec.perturbation, spec.seeds()[1])) if names else env
        obs, _ = wrapped.reset(seed=spec.env_seed(), options={"init_state": spec.init_state, "render": True})
    finally:
        env.close()
    return np.asarray(obs["pixels"][camera])[::-1, ::-1]  # upright, as LeRobot's LIBERO processing turns it


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--graded", type=Path, help="a run folder of graded perturbations")
    parser.add_argument("--group", default="camera")
    parser.add_argument("--levels", default="1,3,5")
    parser.add_argument("--official", type=Path, help="a run folder of official variants")
    parser.add_argument("--official-count", type=int, default=4, help="official variants shown: spread by change")
    parser.add_argument("--init-state", type=int, default=0)
    parser.add_argument("--camera", default="image")
    parser.add_argument(
        "--no-official-outcomes", action="store_true", help="the official run is of another policy: no outcomes"
    )
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells: list[tuple[str, dict[str, Any], Any]] = []  # (label, record, spec)
    base: tuple[str, dict[str, Any], Any] | None = None
    if args.graded is not None:
        specs = _planned(args.graded)
        records = [r for r in _records(args.graded) if r["init_state"] == args.init_state and r["variant"] in specs]
        for level in (int(v) for v in args.levels.split(",")):
            for r in records:
                p = r["perturbation"]
                if p["group"] == args.group and p["level"] == level:
                    cells.append((f"ours, level {level}", r, specs[r["variant"]]))
                    break
        from dataclasses import replace

        from tlcbench.bench.engine.episodes import NO_PERTURBATION

        if cells:
            plain = replace(cells[0][2], perturbation=NO_PERTURBATION)
            base = ("unperturbed", {}, plain)
    if args.official is not None:
        specs = _planned(args.official)
        chosen = [r for r in _records(args.official) if (r.get("official") or {}).get("category") == args.group]
        chosen = [r for r in chosen if r.get("change")]
        chosen.sort(key=lambda r: r["change"]["pixels"][args.camera]["mae"])
        if chosen:
            picks = np.linspace(0, len(chosen) - 1, min(args.official_count, len(chosen))).round().astype(int)
            for i in dict.fromkeys(int(i) for i in picks):
                r = chosen[i]
                name = r["official"]["variant"]
                view = name.split("_view_")[-1].split("_initstate")[0] if "_view_" in name else name[-24:]
                shown_record = {k: v for k, v in r.items() if k != "success"} if args.no_official_outcomes else r
                cells.append((f"LIBERO-plus {view}", shown_record, specs[r["variant"]]))
    shown = ([base] if base else []) + cells
    if not shown:
        raise SystemExit("no episode matches: check --group, --init-state and the run folders")
    figure, axes = plt.subplots(1, len(shown), figsize=(2.2 * len(shown), 2.9), squeeze=False)
    for ax, (label, record, spec) in zip(axes[0], shown, strict=True):
        ax.imshow(_first_frame(spec, args.camera))
        ax.set_xticks([])
        ax.set_yticks([])
        lines = [label]
        if record.get("change"):
            c = record["change"]["pixels"][args.camera]
            lines.append(f"MAE {c['mae']:.1f}, SSIM {c['ssim']:.2f}")
        if "success" in record:
            lines.append("success" if record["success"] else f"failure ({record['steps']} steps)")
        ax.set_title("\n".join(lines), fontsize=6.5)
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=130)
    print(args.out)


if __name__ == "__main__":
    main()
