"""Paired comparison of two ``nbf eval`` runs of the same draw (A, then B): per setting, the
two arms' init and fit MPJPE / PA-MPJPE / PCKh, fit − init in each arm (mean, per cent of
the init, paired 95 % bootstrap interval), B's fit − A's fit and B's init − A's init. Checks
first that both runs scored the same images with the same AdvOcc positions; with
``--own-corners`` (two networks, each at its own adversarial positions) only the images.

    python experiments/compare_evals.py RUN_A RUN_B [--own-corners] [--out ab.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from nbf.eval.report import paired_difference


def load(run: Path):
    return (json.loads((run / "results.json").read_text()),
            dict(np.load(run / "samples.npz")))


def line(name: str, d: dict, base: float | None = None) -> str:
    rel = f" ({100 * d['mean'] / base:+.1f} %)" if base else ""
    return (f"  {name}: {d['mean']:+.1f} mm{rel}, 95 % {d['low']:+.1f} … {d['high']:+.1f}, "
            f"lower on {d['wins']} of {d['n']}")


def compare(a_dir: Path, b_dir: Path, own_corners: bool = False) -> tuple[dict, list[str]]:
    (ra, sa), (rb, sb) = load(a_dir), load(b_dir)
    out, text = {}, []
    for s in ra["settings"]:
        if s not in rb["settings"]:
            continue
        for k in ("index",) if own_corners else ("index", "corner"):
            if not np.array_equal(sa[f"{s}/{k}"], sb[f"{s}/{k}"]):
                raise SystemExit(f"{s}: the runs differ in {k}: not the same draw")
        rec = {"A": ra["settings"][s], "B": rb["settings"][s]}
        init_gap = float(np.abs(sa[f"{s}/init/mpjpe"] - sb[f"{s}/init/mpjpe"]).max())
        rec["init_max_abs_difference_mm"] = init_gap
        text.append(f"{s}: n={rec['A']['init']['n']}, init A/B differ by at most "
                    f"{init_gap:.3f} mm")
        fits = f"{s}/fit/mpjpe" in sa and f"{s}/fit/mpjpe" in sb  # not with --ablation init
        for arm, r, smp in (("A", ra, sa), ("B", rb, sb)):
            m = r["settings"][s]
            fit = (f", fit {m['fit']['mpjpe']:.1f} / {m['fit']['pa_mpjpe']:.1f} / "
                   f"{m['fit']['pckh']:.1f}") if fits else ""
            text.append(f"  {arm}: init {m['init']['mpjpe']:.1f} / {m['init']['pa_mpjpe']:.1f} / "
                        f"{m['init']['pckh']:.1f}{fit} (MPJPE / PA-MPJPE / PCKh)")
        for metric in ("mpjpe", "pa_mpjpe"):
            ia = sa[f"{s}/init/{metric}"]
            for arm, smp in (("A", sa), ("B", sb)) if fits else ():
                d = paired_difference(smp[f"{s}/init/{metric}"], smp[f"{s}/fit/{metric}"])
                rec[f"{arm}_fit_minus_init_{metric}"] = d
                text.append(line(f"{arm} fit − init {metric}", d, float(np.nanmean(ia))))
            for stage in ("init", "fit") if fits else ("init",):
                d = paired_difference(sa[f"{s}/{stage}/{metric}"], sb[f"{s}/{stage}/{metric}"])
                rec[f"B_{stage}_minus_A_{stage}_{metric}"] = d
                text.append(line(f"B {stage} − A {stage} {metric}", d))
        if fits:
            moved = np.abs(sa[f"{s}/fit/joints3d"] - sb[f"{s}/fit/joints3d"]).max(axis=(1, 2))
            rec["fits_differ"] = int((moved > 1e-3).sum())
            text.append(f"  fits differ (> 1 mm at some joint) on {rec['fits_differ']} images")
        out[s] = rec
    return out, text


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    p.add_argument("--own-corners", action="store_true",
                   help="two networks: each run's AdvOcc positions are its own")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    out, text = compare(args.a, args.b, args.own_corners)
    print("\n".join(text))
    if args.out:
        args.out.write_text(json.dumps(dict(a=str(args.a), b=str(args.b), settings=out),
                                       indent=1) + "\n")


if __name__ == "__main__":
    main()
