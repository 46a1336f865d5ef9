"""The pipeline's Markdown report: one table per scenario and simulator, each naming its
scenario, beside the report's Table I (``docs/report.md``) where the scenario is its setting."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

REPORT_TABLE_I: dict[str, dict[str, float]] = {
    "cec": {"per_step_ms": 175.14, "err_trans": 109.32, "err_rot": 103.34, "total_cpu_s": 42.09},
    "gpi": {"per_step_ms": 0.301, "err_trans": 102.20, "err_rot": 89.93, "total_cpu_s": 0.134},
}
"""The seed report's Table I (course2025 scenario, course metric, one unseeded run)."""

QUICK_BANNER = (
    "> **Quick (reduced) run.** A small GPI grid, few demonstrations, DAgger rounds, epochs "
    "and seeds: these numbers check that the pipeline works end to end. They are not "
    "comparable with a full run's, nor with the report's Table I."
)
"""The first paragraph of a quick run's report."""


def _pm(stats: Mapping[str, float], digits: int = 1) -> str:
    return f"{stats['mean']:.{digits}f} ± {stats['std']:.{digits}f}"


def _method(record: Mapping[str, Any]) -> str:
    """The record's method; else from its policy name ('gpi-tabular:gpi' → 'gpi')."""
    if "method" in record:
        return str(record["method"])
    kind = str(record["policy"]).split(":")[0]
    return {"gpi-tabular": "gpi"}.get(kind, kind)


def _latency(record: Mapping[str, Any]) -> str:
    lat = record.get("latency_us")
    if not lat:
        return "–"
    if lat["median"] >= 1000:
        return f"{lat['median'] / 1e3:.2f} ms (p95 {lat['p95'] / 1e3:.2f})"
    return f"{lat['median']:.0f} µs (p95 {lat['p95']:.0f})"


def _seed_range(records: Sequence[Mapping[str, Any]] | Sequence[int]) -> str:
    seeds = (records[0]["seeds"] if isinstance(records[0], Mapping) else records) if records else []
    return f"{len(seeds)} noise seeds ({seeds[0]}–{seeds[-1]})" if seeds else "no seeds"


def _cost_cells(
    record: Mapping[str, Any],
    show: bool,
    bound: float | None,
    cec: float | None = None,
    safety: float | None = None,
) -> list[str]:
    """Mean stage cost (± std) and its ratios to the bound, to the safety reference and to the
    CEC's (on the same seeds), when the table has them."""
    cells = []
    cost = record.get("mean_stage_cost")
    if show:
        cells.append(_pm(cost, 3) if cost else "–")
    for reference in (bound, safety, cec):
        if reference is not None:
            cells.append(f"{cost['mean'] / reference:.2f}×" if cost else "–")
    return cells


def _cec_cost(rows: Sequence[Mapping[str, Any]]) -> float | None:
    """The CEC row's mean stage cost, if the table has one."""
    for r in rows:
        if _method(r) == "cec" and r.get("mean_stage_cost"):
            return float(r["mean_stage_cost"]["mean"])
    return None


def kinematic_table(
    rows: Sequence[Mapping[str, Any]],
    table_i: bool = False,
    bound: float | None = None,
    safety: float | None = None,
) -> list[str]:
    """Markdown lines of one scenario's kinematic table (one row per record); ``bound`` and
    ``safety``: the perfect-information bound's and the safety reference's mean stage cost."""
    show_cost = any("mean_stage_cost" in r for r in rows)
    cec = _cec_cost(rows)
    header = ["method", "per-step time (1 state, 1 thread)"]
    header += ["mean stage cost"] if show_cost else []
    header += ["cost ÷ bound"] if bound is not None else []
    header += ["cost ÷ safety ref."] if safety is not None else []
    header += ["cost ÷ CEC's"] if cec is not None else []
    header += ["course err_trans", "course err_rot", "aligned err_trans", "aligned err_rot"]
    header += ["seeds with a collision", "min clearance [m]"]
    header += ["report's Table I (trans / rot, per step)"] if table_i else []
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for r in rows:
        clearance, ref = r.get("min_clearance_m"), REPORT_TABLE_I.get(_method(r))
        cells = [_method(r), _latency(r), *_cost_cells(r, show_cost, bound, cec, safety)]
        cells += [_pm(r[m][e]) for m in ("course", "aligned") for e in ("err_trans", "err_rot")]
        cells += [f"{r['collisions']['seeds']}/{len(r['seeds'])}"]
        cells += [f"{clearance['min']:.3f}" if clearance else "– (no obstacles)"]
        if table_i:
            ref = ref or {}
            text = f"{ref.get('err_trans', 0):.2f} / {ref.get('err_rot', 0):.2f}"
            cells += [f"{text}, {ref['per_step_ms']} ms" if ref else "–"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _mujoco_table(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    show_cost = any("mean_stage_cost" in r for r in rows)
    header = ["method", "seeds", *(["mean stage cost"] if show_cost else [])]
    header += ["course err_trans", "course err_rot", "kinematic err_trans (same seeds)", "gap"]
    header += ["seeds with a contact"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for r in rows:
        gap = (r.get("gap") or {}).get("course", {}).get("err_trans", {})
        kin, rel = gap.get("kinematic"), gap.get("rel")
        contacts = r.get("mujoco", {}).get("contact_collisions", {}).get("seeds", "–")
        cells = [_method(r), str(len(r["seeds"])), *_cost_cells(r, show_cost, None)]
        cells += [_pm(r["course"]["err_trans"]), _pm(r["course"]["err_rot"])]
        cells += ["–" if kin is None else f"{kin:.1f}"]
        cells += ["–" if rel is None else f"{100 * rel:+.1f} %", f"{contacts}/{len(r['seeds'])}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _preamble(
    kinematic: Sequence[Mapping[str, Any]], meta: Mapping[str, Any], quick: bool, table_i: bool
) -> list[str]:
    lines = ["# torchctrl results", ""]
    if quick:
        lines += [QUICK_BANNER, ""]
    lines += [
        f"Generated by `torchctrl pipeline` (torchctrl {meta.get('torchctrl_version')}, "
        f"commit {meta.get('git_commit')}, {meta.get('date')}).",
        "",
        f"Kinematic simulator: {_seed_range(kinematic)}, the same noise sequence for every "
        "method (common random numbers); mean ± std over seeds. **course** metric: "
        "Σ‖p_{k+1} − r_k‖ and Σ|θ_{k+1} − α_k| (the report's Table I); **aligned**: "
        "Σ‖p_k − r_k‖, Σ|θ_k − α_k|; **mean stage cost**: the stage cost of "
        "`docs/problem.md` on the aligned error, undiscounted, averaged over the episode's "
        "steps.",
        "",
    ]
    if table_i:
        lines += ["The report's Table I numbers are from one unseeded run.", ""]
    return lines


def _bound_line(name: str, bound: Mapping[str, Any]) -> str:
    """One sentence with the scenario's noise-free optimum and perfect-information bound."""
    free, clair = bound["noise_free"], bound["clairvoyant"]["mean_stage_cost"]
    return (
        f"How far from optimal, scenario `{name}`: the noise-free full-episode optimum has a "
        f"mean stage cost of {free['mean_stage_cost']:.3f}; the perfect-information "
        f"(clairvoyant) lower bound is {clair['mean']:.3f} ± {clair['std']:.3f} over "
        f"{clair['draws']} noise draws ({bound['solver']['failed_problems']} failed). "
        '"cost / bound" is each policy\'s optimality gap (1 would be optimal; the bound is '
        "only as tight as the NLP solver: docs/bound.md)." + _safety_sentence(bound)
    )


def _safety_sentence(bound: Mapping[str, Any]) -> str:
    """The safety reference's sentence of :func:`_bound_line` ("" if it is absent)."""
    safety = bound.get("safety_reference")
    if safety is None:
        return ""
    margin, risk = safety["margin_m"], safety["collision_risk"]
    head = (
        f" The safety reference, the noise-free optimum kept δ = {margin:.3f} m "
        f"(z_(1−ε)·σ_p, ε = {risk:g}: one step of noise crosses it with probability ε) outside "
        "every keep-out disc, "
    )
    if safety["mean_stage_cost"] is None:
        return head + "did not converge from any start."
    cost, clair = safety["mean_stage_cost"], bound["clairvoyant"]["mean_stage_cost"]["mean"]
    price = f" ({cost / clair:.2f}× the bound: the price of that margin)" if clair else ""
    return head + (
        f'costs {cost:.3f}{price}; it is not a bound, and "cost ÷ safety ref." is what a '
        "policy loses beyond the margin."
    )


def noise_sweep_section(sweep: Mapping[str, Any], figure: str | None = None) -> list[str]:
    """Markdown lines of one :func:`torchctrl.robustness.noise_sweep` result: a table of mean
    stage cost and colliding seeds per policy and noise scale, then ``figure`` (a
    :func:`torchctrl.plotting.plot_noise_sweep` PNG, path relative to the report) if given."""
    name, seeds, scales = sweep["scenario"], sweep["seeds"], sweep["scales"]
    lines = [f"## Scenario `{name}`: robustness to the noise level", ""]
    lines += [
        f"Mean stage cost / seeds with a collision (of {len(seeds)}) at each multiple of the "
        f"scenario's noise σ, {_seed_range(seeds)}, the same draws scaled for every policy.",
        "",
        "| method | " + " | ".join(f"{s:g}× σ" for s in scales) + " |",
        "|" + " --- |" * (len(scales) + 1),
    ]
    for method, row in sweep["policies"].items():
        pairs = zip(row["mean_stage_cost"], row["colliding_seeds"], strict=True)
        lines.append(f"| {method} | " + " | ".join(f"{c:.3f} / {h}" for c, h in pairs) + " |")
    return lines + ["", *([f"![noise sweep, scenario {name}]({figure})", ""] if figure else [])]


def markdown_report(
    kinematic: Sequence[Mapping[str, Any]],
    mujoco: Sequence[Mapping[str, Any]],
    meta: Mapping[str, Any],
    figures: Sequence[Mapping[str, str]] = (),
    *,
    scenarios: Mapping[str, str] | None = None,
    quick: bool = False,
    table_i_scenario: str | None = None,
    bounds: Mapping[str, Mapping[str, Any]] | None = None,
    sweeps: Sequence[Mapping[str, Any]] = (),
    warnings: Sequence[str] = (),
    notes: Sequence[str] = (),
) -> str:
    """The Markdown report of :func:`torchctrl.metrics.summarize`-style ``kinematic`` and
    ``mujoco`` records (per scenario: a kinematic table, with Table I's column for
    ``table_i_scenario`` and a cost ÷ bound column from ``bounds``, a ``torchctrl bound`` result per
    name; the MuJoCo table), the ``sweeps`` (:func:`noise_sweep_section`) and the ``figures``
    (``{"path", "caption"}``, relative to the report); ``meta``: provenance; ``scenarios``: name →
    description; ``quick`` opens with :data:`QUICK_BANNER`; each of ``warnings`` (e.g. no
    fine-tuned network passed validation) is a bold line after the preamble, each of
    ``notes`` (e.g. which student the MLP was fine-tuned from) a plain one after them."""
    from torchctrl.bound import safety_reference_cost

    descriptions = dict(scenarios or {})
    names = list(dict.fromkeys(r["scenario"] for r in kinematic))
    lines = _preamble(kinematic, meta, quick, table_i_scenario in names)
    for warning in warnings:
        lines += [f"**Warning:** {warning}.", ""]
    for note in notes:
        lines += [f"{note}.", ""]
    number = 0
    for name in names:
        rows = [r for r in kinematic if r["scenario"] == name]
        number += 1
        bound = bounds[name] if bounds and name in bounds else None
        about = f" ({descriptions[name]})" if name in descriptions else ""
        lines += [f"## Scenario `{name}` (kinematic)", ""]
        caption = f"Scenario `{name}`{about}, kinematic simulator, {_seed_range(rows)}."
        lines += [f"**Table {number}.** {caption}", ""]
        clair = None if bound is None else float(bound["clairvoyant"]["mean_stage_cost"]["mean"])
        safety = None if bound is None else safety_reference_cost(bound)
        lines += [*kinematic_table(rows, name == table_i_scenario, clair, safety), ""]
        lines += [] if bound is None else [_bound_line(name, bound), ""]
    for name in dict.fromkeys(r["scenario"] for r in mujoco):
        rows = [r for r in mujoco if r["scenario"] == name]
        number += 1
        caption = f"Scenario `{name}` in MuJoCo (the physics is the plant), {_seed_range(rows)}"
        lines += [f"## Scenario `{name}` in MuJoCo", "", f"**Table {number}.** {caption}; "]
        lines[-1] += "gap = MuJoCo vs the kinematic simulator on the same seeds."
        lines += ["", *_mujoco_table(rows), ""]
    for sweep in sweeps:
        lines += noise_sweep_section(sweep, sweep.get("figure"))
    if figures:
        lines += ["## Figures", ""]
        for index, fig in enumerate(figures, start=1):
            lines += [f"![{fig['caption']}]({fig['path']})", ""]
            lines += [f"*Figure {index}.* {fig['caption']}.", ""]
    return "\n".join(lines)
