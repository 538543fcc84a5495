"""What the demo's report states, computed from the results: tables and plain statements.

- :func:`comparisons` / :func:`lidar_checks`: where the fused model does or does not beat a baseline,
  and the checks of "the LiDAR must carry the motion", each with its figures.
- :func:`prior_checks`: the learned models against their own fitted priors alone (the priors-alone rows).
- :func:`metrics_tables` / :func:`length_table` / :func:`missing_lengths`: the metrics on the test worlds.
- :func:`uncertainty_table` / :func:`calibration_word` / :func:`calibration_fit_text`: the sigmas and
  their calibration, in numbers and words.

Every function takes parts of the results JSON (``demo.json``, ``eval/metrics.json``) and returns text.
"""

from __future__ import annotations

import math

import numpy as np

from transfusionodom.axes import AXES
from transfusionodom.demo.plan import LABELS
from transfusionodom.evaluation.report import fmt, markdown_table
from transfusionodom.interpret.uncertainty import COVERAGE_RANGES


def mean_ate(result: dict, name: str) -> float:
    """A method's ATE RMSE (m) averaged over the test worlds; NaN when the method is absent."""
    m = result["methods"].get(name)
    return float(np.mean([m["sequences"][s]["ate_rmse"] for s in result["sequences"]])) if m else float("nan")


def comparisons(result: dict, fused: str = "fused") -> list[str]:
    """Statements 'fused beats / does not beat X' on pooled t_rel and mean ATE over the test worlds."""
    methods = result["methods"]
    if fused not in methods:
        return ["The fused model has no prediction (its training or prediction failed)."]
    out = []
    f_all = methods[fused]["all"]
    f_ate = mean_ate(result, fused)
    for name, m in methods.items():
        if name == fused:
            continue
        ate = mean_ate(result, name)
        t_f, t_b = f_all["t_rel"], m["all"]["t_rel"]
        parts = []
        if t_f is not None and t_b is not None and math.isfinite(t_f) and math.isfinite(t_b):
            parts.append(f"t_rel {'beats' if t_f < t_b else 'does NOT beat'} ({t_f:.2f} vs {t_b:.2f} %)")
        parts.append(f"ATE {'beats' if f_ate < ate else 'does NOT beat'} ({f_ate:.2f} vs {ate:.2f} m)")
        both = length_pairs(f_all, m["all"])
        worse = [k for k, (a, b) in both.items() if not a < b]
        if worse and len(worse) < len(both):
            parts.append(f"does NOT beat it on the {', '.join(worse)} m segments")
        out.append(f"- fused vs **{LABELS.get(name, name)}**: " + "; ".join(parts))
    return out



def pooled_t_rel(methods: dict, name: str) -> float:
    """A method's pooled t_rel (%) over the test worlds; NaN when it has none (no devkit segment)."""
    v = methods.get(name, {}).get("all", {}).get("t_rel")
    return float(v) if v is not None and math.isfinite(float(v)) else float("nan")


def word(ok: bool) -> str:
    """How a check's line ends: **holds** or **does not hold**."""
    return "**holds**" if ok else "**does not hold**"

def lidar_checks(result: dict, rel: dict | None) -> list[str]:
    """The checks of "the LiDAR must carry the motion", computed from this run: each line says the
    figures and whether it holds (pooled t_rel and mean ATE over the test worlds; the reliance slopes)."""
    methods = result["methods"]

    t = lambda name: pooled_t_rel(methods, name)   # noqa: E731

    lines = []
    lo, io, fu = t("lidar_only"), t("imu_only"), t("fused")
    lines.append(f"- learned LiDAR-only t_rel <= 10 %: {lo:.2f} % — {word(lo <= 10.0)}")
    best_uni = min(lo, io)
    lines.append(f"- fused t_rel < 0.8 x min(LiDAR-only, IMU-only) = {0.8 * best_uni:.2f} %: {fu:.2f} % — "
                 f"{word(fu < 0.8 * best_uni)}")
    beaten = [n for n in ("zero", "constant-velocity", "imu") if n in methods]
    ok = all(fu < t(n) and mean_ate(result, "fused") < mean_ate(result, n) for n in beaten)
    lines.append(f"- fused beats {', '.join(LABELS.get(n, n) for n in beaten)} on t_rel and ATE — {word(ok)}")
    if rel and "LiDAR still" in rel.get("variants", {}):
        a, b = rel["variants"]["as recorded"]["x"]["slope"], rel["variants"]["LiDAR still"]["x"]["slope"]
        cut = 1.0 - b / a if a else float("nan")
        lines.append(f"- holding the LiDAR still cuts the fused forward-motion slope by >= 50 %: {a:.2f} -> {b:.2f} "
                     f"({100 * cut:.0f} %) — {word(cut >= 0.5)}")
    if "kiss-icp" in methods:
        k = t("kiss-icp")
        lines.append(f"- stretch: fused t_rel <= 3 x KISS-ICP's ({3 * k:.2f} %): {fu:.2f} % — {word(fu <= 3 * k)}")
    return lines


def prior_checks(result: dict) -> list[str]:
    """The checks that the learned part earns its place, computed from this run's test worlds (pooled t_rel):
    fused <= 0.8 x min(fused priors alone, LiDAR-only ICP prior alone, LiDAR-only, IMU-only), and the learned
    LiDAR-only model <= its ICP prior alone. A run without the priors-alone rows (written before they
    existed, or their prediction failed) gets a line saying so instead."""
    methods = result["methods"]

    t = lambda name: pooled_t_rel(methods, name)   # noqa: E731

    def missing(names):
        gone = [LABELS.get(n, n) for n in names if n not in methods]
        return (f"not computed: this run has no row for {' / '.join(gone)} (a run from before these rows "
                "existed, or their prediction failed)") if gone else None

    def verdict(ok: bool, *values) -> str:
        if not all(math.isfinite(v) for v in values):
            return "**not computed** (t_rel undefined: no test world is long enough for a devkit segment)"
        return word(ok)

    refs = ("fused_priors", "lidar_only_prior", "lidar_only", "imu_only")
    lines = []
    miss = missing(("fused", *refs))
    if miss:
        lines.append(f"- fused t_rel <= 0.8 x min(fused priors alone, LiDAR-only ICP prior alone, LiDAR-only, "
                     f"IMU-only): {miss}")
    else:
        vals = {n: t(n) for n in refs}
        best = min(vals.values()) if all(math.isfinite(v) for v in vals.values()) else float("nan")
        inner = ", ".join(f"{LABELS.get(n, n)} {fmt(v, '{:.2f}')}" for n, v in vals.items())
        lines.append(f"- fused t_rel <= 0.8 x min({inner}) = {fmt(0.8 * best, '{:.2f}')} %: "
                     f"{fmt(t('fused'), '{:.2f}')} % — " + verdict(t("fused") <= 0.8 * best, t("fused"), best))
    miss = missing(("lidar_only", "lidar_only_prior"))
    lo, lp = t("lidar_only"), t("lidar_only_prior")
    lines.append("- learned LiDAR-only t_rel <= its ICP prior alone: "
                 + (miss or f"{fmt(lo, '{:.2f}')} % vs {fmt(lp, '{:.2f}')} % — " + verdict(lo <= lp, lo, lp)))
    return lines


def gate_lines(gates: dict) -> list[str]:
    """Per model with a stored correction gate (:mod:`transfusionodom.inference.gate`): the fraction of its
    decoders' correction kept per axis and the RMS errors, on the held-out pairs it was fitted on, of its
    priors alone, the full model and the gated one (translation mm and rotation deg, norms over the axes)."""
    lines = []
    for name, g in gates.items():
        if not g:
            continue
        kept = ", ".join(f"{a} {k:.2f}" for a, k in zip(AXES, g["kept"]))
        norm = lambda v, sl, f: f * math.sqrt(sum(x * x for x in v[sl]))      # noqa: E731
        t = " / ".join(f"{norm(g[k], slice(0, 3), 1e3):.1f}" for k in ("rms_priors", "rms_full", "rms_gated"))
        r = " / ".join(f"{norm(g[k], slice(3, 6), 180 / math.pi):.4f}" for k in ("rms_priors", "rms_full", "rms_gated"))
        lines.append(f"- {LABELS.get(name, name)}: kept {kept} (on {g['pairs']} pairs of "
                     f"{', '.join(g.get('seqs') or []) or 'validation'}; RMS error there, priors alone / learned in "
                     f"full / kept: translation {t} mm, rotation {r} deg)")
    return lines


def length_pairs(a: dict, b: dict) -> dict[str, tuple[float, float]]:
    """{length: (t_rel of a, t_rel of b)} over the segment lengths both have (pooled ``all`` entries)."""
    out = {}
    for k, v in (a.get("per_length") or {}).items():
        w = (b.get("per_length") or {}).get(k)
        if w and v["segments"] and w["segments"] and math.isfinite(v["t_rel"]) and math.isfinite(w["t_rel"]):
            out[k] = (v["t_rel"], w["t_rel"])
    return out


def per_length(method: dict) -> dict:
    """A method's pooled per-length entries {"100": {"t_rel", "r_rel", "segments"}, ...}."""
    return method["all"].get("per_length") or {}


def first_method(result: dict) -> dict:
    """Every method is scored on the same segments: the first one's counts stand for all."""
    return result["methods"][next(iter(result["methods"]))]


def length_table(result: dict) -> str:
    """Pooled t_rel (%) per devkit segment length, one row per method, and the segment counts."""
    first = per_length(first_method(result))
    rows = [[LABELS.get(n, n), *[fmt(per_length(m)[k]["t_rel"], "{:.2f}") if k in per_length(m) else "-"
                                 for k in first]] for n, m in result["methods"].items()]
    rows.append(["segments", *[str(v["segments"]) for v in first.values()]])
    return markdown_table(["t_rel % over", *[f"{k} m" for k in first]], rows)


def missing_lengths(result: dict) -> list[str]:
    """Devkit segment lengths with no segment in any test world (the worlds are shorter)."""
    return [k for k, v in per_length(first_method(result)).items() if not v["segments"]]


def calibration_word(inside_1sigma: float) -> str:
    """Plain words for the share of errors inside the predicted 1 sigma (Gaussian: 68 %)."""
    if inside_1sigma > 0.85:
        return "the predicted sigmas are too large (over-conservative)"
    if inside_1sigma < 0.5:
        return "the predicted sigmas are too small (over-confident)"
    return "roughly calibrated at 1 sigma"


def pooled_uncertainty(unc: dict, kind: str) -> dict | None:
    """Coverage and NLL per axis pooled over the test worlds (weighted by their pairs) from the
    demo's ``uncertainty`` entries; ``kind`` is ``calibrated`` or ``raw``; None when absent."""
    entries = [v for v in unc.values() if v.get(kind)]
    if not entries or len(entries) != len(unc):
        return None
    n = np.array([v["n"] for v in entries], dtype=np.float64)
    w = n / n.sum()
    out = {"n": int(n.sum()), "inside": {}, "nll": {}}
    for a in AXES:
        out["inside"][a] = {k: float(sum(wi * v[kind]["inside"][a][k] for wi, v in zip(w, entries)))
                            for k in ("1", "2", "3")}
        out["nll"][a] = float(sum(wi * v[kind]["nll"][a] for wi, v in zip(w, entries)))
    return out


def uncertainty_table(unc: dict) -> tuple[str, list[str]]:
    """The raw vs calibrated coverage and NLL table per axis (pooled over the test worlds) and the
    computed statements of the issue's acceptance check (coverage ranges, NLL lower)."""
    cal, raw = pooled_uncertainty(unc, "calibrated"), pooled_uncertainty(unc, "raw")
    if cal is None:
        return "", []

    def cov(c, a):
        return " / ".join(f"{100 * c['inside'][a][k]:.1f}" for k in ("1", "2", "3"))

    rows = [[a, cov(raw, a) if raw else "-", cov(cal, a), fmt(raw["nll"][a], "{:.3f}") if raw else "-",
             fmt(cal["nll"][a], "{:.3f}")] for a in AXES]
    table = markdown_table(["axis", "raw inside 1/2/3 σ %", "calibrated inside 1/2/3 σ %", "raw NLL", "calibrated NLL"],
                           rows)
    lines = []
    ranges = ", ".join(f"{100 * lo:g}-{100 * hi:g}" for lo, hi in COVERAGE_RANGES.values())
    bad = [f"{a} {k}σ {100 * cal['inside'][a][k]:.1f} %" for a in AXES for k, (lo, hi) in COVERAGE_RANGES.items()
           if not lo <= cal["inside"][a][k] <= hi]
    lines.append(f"Calibrated 1 / 2 / 3 σ coverage within {ranges} % on every axis: "
                 + ("**yes**" if not bad else f"**no** (outside: {', '.join(bad)})") + f" ({cal['n']} test pairs).")
    if raw:
        worse = [a for a in AXES if not cal["nll"][a] < raw["nll"][a]]
        lines.append("Calibrated NLL lower than the raw one on every axis: "
                     + ("**yes**" if not worse else f"**no** (not on {', '.join(worse)})") + ".")
    else:
        lines.append("No raw sigmas (NN_sigma_raw.txt) in the predictions: the raw vs calibrated comparison is missing.")
    return table, lines


ROW_METRICS = ("t_rel", "r_rel", "ate_rmse", "rpe_trans_rmse", "rpe_rot_rmse_deg")


def coinciding_rows(result: dict, rel: float = 1e-6) -> str:
    """A sentence naming the rows of the metrics table whose every metric on every test world agrees to
    ``rel`` (relative): two methods that predict the same trajectory (e.g. a learned model whose correction
    is zero and its priors alone); or that no two rows coincide."""
    def close(a, b) -> bool:
        if a is None or b is None:
            return a is None and b is None
        a, b = float(a), float(b)
        if not (math.isfinite(a) and math.isfinite(b)):
            return math.isnan(a) and math.isnan(b) or a == b
        return abs(a - b) <= rel * max(abs(a), abs(b), 1e-12)

    names = list(result["methods"])
    same = []
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            ma, mb = result["methods"][a]["sequences"], result["methods"][b]["sequences"]
            if all(close(ma[s].get(k), mb[s].get(k)) for s in result["sequences"] for k in ROW_METRICS):
                same.append(f"{LABELS.get(a, a)} and {LABELS.get(b, b)}")
    if not same:
        return "No two rows coincide (every pair differs in some metric of some test world)."
    return ("These rows coincide, every metric on every test world equal to 6 digits: " + "; ".join(same) + ".")


def metrics_tables(result: dict) -> str:
    seqs = result["sequences"]
    names = list(result["methods"])
    header = ["method", *[f"{s} {k}" for s in seqs for k in ("t_rel %", "r_rel °/100m", "ATE m", "RPE m", "RPE °")],
              "all t_rel %", "all r_rel"]
    rows = []
    for n in names:
        m = result["methods"][n]
        row = [LABELS.get(n, n)]
        for s in seqs:
            e = m["sequences"][s]
            row += [fmt(e["t_rel"], "{:.2f}"), fmt(e["r_rel"], "{:.2f}"), fmt(e["ate_rmse"], "{:.2f}"),
                    fmt(e["rpe_trans_rmse"], "{:.3f}"), fmt(e["rpe_rot_rmse_deg"], "{:.3f}")]
        row += [fmt(m["all"]["t_rel"], "{:.2f}"), fmt(m["all"]["r_rel"], "{:.2f}")]
        rows.append(row)
    return markdown_table(header, rows)


def calibration_fit_text(overrides) -> str:
    """Where the demo's calibration was fitted and how its bins are set, from its ``calibration.*`` overrides."""
    kv = dict(o.split("=", 1) for o in overrides if str(o).startswith("calibration.") and "=" in str(o))
    q = float(kv.get("calibration.bin_quantile", 0.0))
    worlds = int(kv.get("calibration.train_worlds", 0) or 0)
    train = (f"{worlds} of the training worlds (`calibration.train_worlds`)" if worlds > 0
             else "the training worlds")
    where = (f"every pair of {train} and the validation world (`calibration.fit_on=train+val`)"
             if kv.get("calibration.fit_on") == "train+val" else "the validation world's pairs")
    how = (f"each bin of the map set by its {100 * q:.2f} % quantile of |error| (`calibration.bin_quantile`), so "
           "that the few pairs where the model fails do not widen it for the rest" if q > 0
           else "each bin of the map set by its RMS error")
    return f", here on {where}, {how}."
