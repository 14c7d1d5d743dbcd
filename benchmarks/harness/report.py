"""``report``: Table 1, the figures and the aggregate metrics of a results folder."""

from __future__ import annotations

import json
from pathlib import Path

from harness.anchors import anchor_table, load_anchors
from harness.figures import curves, overview, summary_figure
from harness.records import AXIS_LABELS, ORDER, SCORE_RULE, episodes_text, load, load_minutes, measured_minutes, system_rank
from harness.stats import final_rows
from harness.tables import (
    aggregate,
    before_after_table,
    budget_runs,
    budget_table,
    claim_table,
    per_env_table,
    phase_table,
    phase_variant_table,
    provenance_table,
    sawtooth_table,
)
from harness.versus import phase_diagnostics_table, versus_table


def report(out: Path, minutes_path: Path | None = None, anchors_path: Path | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = load(out)
    if not rows:
        raise SystemExit(f"no finished runs under {out / 'runs'}")
    timing = load_minutes(minutes_path)
    for r in rows:
        r["minutes"] = measured_minutes(timing, r) if timing else r["wall_seconds"] / 60
    figures = out / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    main_rows = [r for r in rows if not r["budget_of"]]
    final = final_rows(main_rows)
    systems = sorted({k[0] for k in final}, key=system_rank)
    envs = sorted({k[1] for k in final})
    scales = sorted({r["scale"] for r in rows})

    # the aggregate compares the systems on the envs where every one of them ran: an env that one system
    # lacks would give the others a normalised 1.0 of their own
    compared = [e for e in envs if all(any(k[:2] == (s, e) for k in final) for s in systems)] or envs
    left_out = f"; left out of the aggregate, not run by every system: {', '.join(sorted(set(envs) - set(compared)))}"
    lines = [
        f"# Results (scale {', '.join(map(str, scales))}; envs: {', '.join(compared)}"
        + (left_out if len(compared) < len(envs) else "")
        + ")",
        "",
    ]
    minutes_label = "minutes (measured alike)" if timing else "wall minutes"
    lines += [
        f"Score: {SCORE_RULE.format(episodes=episodes_text(out))}. +-: the sample std (ddof = 1) over runs. "
        "Normalised IQM: the interquartile mean of score / the best system's mean on that env (0 is a return of 0), "
        "with a 95% bootstrap interval that resamples seeds within each env (2,000 resamples); an env where some "
        "system's mean score is not above 0 is left out of it, as the ratio means nothing there.",
        "",
    ]
    table, summary = aggregate(final, systems, compared, minutes_label)
    sections: dict[str, list[str]] = {"aggregate": table}
    everywhere = [s for s in systems if all(any(k[:2] == (s, e) for k in final) for e in envs)]
    if len(compared) < len(envs) and len(everywhere) >= 2:
        # the systems that ran every env, compared on all of them (normalised by the best of these systems)
        sections["aggregate"] += ["", f"The systems that ran every env ({', '.join(everywhere)}), over all of them:", ""]
        sections["aggregate"] += aggregate(final, everywhere, envs, minutes_label)[0]
    budget_rows = budget_runs(rows)
    anchors = load_anchors(anchors_path) if anchors_path is not None else None
    sections.update(
        per_env=per_env_table(final, systems, envs),
        claim=claim_table(final, minutes_path),
        budget=budget_table(budget_rows),
        phases=phase_table(out),
        phase_variants=phase_variant_table(final),
        sawtooth=sawtooth_table(main_rows, out),
        anchors=anchor_table(anchors, final, max(r["env_steps"] for r in main_rows)) if anchors is not None else [],
        versus=versus_table(out, main_rows, final, minutes_label, measured=bool(timing)),
        phase_diagnostics=phase_diagnostics_table(out),
    )
    if (out / "before_mask_fix" / "runs").is_dir():
        before = final_rows([r for r in load(out / "before_mask_fix") if not r["budget_of"]])
        sections["before_after"] = before_after_table(final, before)
    sections["provenance"] = provenance_table(out)
    for section in sections.values():
        lines += section
    write_tables(out / "tables", sections)
    (out / "table1.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print("\n".join(lines))

    minutes_axis = AXIS_LABELS["minutes"] if timing else "wall minutes (shared cores)"
    overview(rows, out, plt, minutes_label=minutes_axis, anchors=anchors)
    summary_figure(main_rows, figures / "summary.png", plt, minutes_axis, anchors=anchors)
    # the paper's systems, then variants of them (<system>+<tag>); ablations and sweeps have their own figures
    main_systems = [s for s in systems if s.split("+")[0] in ORDER]
    figure_sets = [
        ("gradient_steps", main_systems, "Figure 1: score against gradient steps", "figure1_score_vs_gradient_steps.png"),
        ("env_steps", main_systems, "Score against env steps", "score_vs_env_steps.png"),
        ("minutes", main_systems, "Score against minutes", "score_vs_minutes.png"),
    ]
    sweep = [s for s in ["droq_utd2", "droq_utd3", "droq_utd9", "droq", "speq"] if s in systems]
    if len(sweep) > 2:
        figure_sets.append(("env_steps", sweep, "Figure 4: DroQ UTD sweep against SPEQ", "figure4_droq_utd_sweep.png"))
    ablations = [
        s for s in ["sac", "speq", "speq_no_dropout", "speq_ensemble", "speq_policy_too", "speq_policy_only"] if s in systems
    ]
    if any(s.startswith("speq_") for s in ablations):
        figure_sets.append(("env_steps", ablations, "Ablations", "ablations.png"))
    for x_key, selected, title, filename in figure_sets:
        x_label = minutes_axis if x_key == "minutes" else AXIS_LABELS[x_key]
        curves(plt, main_rows, x_key, selected, title, figures / filename, x_label, budget=False)
    if budget_rows:
        budget_systems = sorted({r["system"] for r in budget_rows}, key=system_rank)
        title = "Figure 3: all systems at SPEQ's gradient budget"
        path = figures / "figure3_equal_budget.png"
        curves(plt, budget_rows, "gradient_steps", budget_systems, title, path, AXIS_LABELS["gradient_steps"], budget=True)


def write_tables(folder: Path, sections: dict[str, list[str]]) -> None:
    """Each section of ``table1.md`` as ``<folder>/<name>.md``, the files the results pages include."""
    folder.mkdir(parents=True, exist_ok=True)
    for stale in folder.glob("*.md"):
        stale.unlink()
    for name, section in sections.items():
        text = "\n".join(section).strip("\n")
        if text:
            (folder / f"{name}.md").write_text(text + "\n")
