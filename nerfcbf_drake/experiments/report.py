"""REPORT.md from a `paper.run_all` summary, written section by section.

Each section is one function of the summary dict returning its lines (`REPORT_SECTIONS`, in
order); `write_report` joins them, and `paper.run_all` writes the text with the campaign's
Markdown writer (`campaign.report.write_markdown`; its tables are `markdown_table`'s). The
summary's settings are the paper suite's parts, computed from their campaign rows and logs
(`runs.read_part_runs`). Every number comes from the summary (measured runs), every claim
beside it from `PAPER`, the paper's Section V.
"""

from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from nerfcbf_drake.baselines.density import DENSITY_BETA, density_at_distance, distance_at_density
from nerfcbf_drake.baselines.nerf_navigation import (
    PUBLISHED_FIRST_ITERATIONS,
    PUBLISHED_REPLAN_ITERATIONS,
)
from nerfcbf_drake.campaign.report import markdown_table
from nerfcbf_drake.experiments.plan import PAPER_DENSITY_DC, density_part
from nerfcbf_drake.robots.plants import BODY_RADIUS

# A `paper.run_all` summary (summary.json).
Summary = Dict[str, Any]

# The paper's statements, quoted or paraphrased from Section V (nerf_cbf_paper.tex).
PAPER = {
    "si": "No collision; the filter does not intervene until the robot is within ~0.25 m of "
    "the wall, then brings it to a smooth stop (Fig. 3, 4a).",
    "di": "Does not intervene until h approaches 0, then decelerates and stops just before "
    "the wall (Fig. 5a).",
    "nav_si": "NeRF-Navigation applies non-zero intervention even more than 1 m from the wall "
    "and does not prevent the collision (0 m minimum separation) (Fig. 4b).",
    "nav_di": "NeRF-Navigation stays safe only by large interventions; it does not let the "
    "robot approach the wall at all (Fig. 5b).",
    "runtime": "CBF: 0.01 s per step with a safe nominal, 0.095 s for a batch of 10 candidates; "
    "NeRF-Navigation: > 80 s per trajectory (RTX 3090 desktop).",
    "dc_sweep": "The minimum distance in each trial closely matches d_c (Fig. 6 left).",
    "alpha_sweep": "Smaller alpha needs larger maximum interventions (Fig. 6 right). (The text "
    "says the alpha sweep used d_c = 0.5, the caption d_c = 0.1; we use 0.1 as "
    "the caption does.)",
    "density": "The density CBF with d_c = -30 does not intervene even as the distance to the "
    "wall drops to 0; d_c = -40 similar; d_c = -20 finds no safe action. The density "
    "slice at z = 0.5 m peaks at obstacles but is not high at the walls (Fig. 7).",
}


def fmt(s: Optional[Dict[str, float]], digits: int = 3, unit: str = "") -> str:
    """'mean [min, max]' of a `runner.summary_stats` dict."""
    if s is None or s["n"] == 0:
        return "n/a"
    if s["n"] == 1 or abs(s["max"] - s["min"]) < 10**-digits:
        return f"{s['mean']:.{digits}f}{unit}"
    return f"{s['mean']:.{digits}f}{unit} [{s['min']:.{digits}f}, {s['max']:.{digits}f}]"


def label(predictor: str) -> str:
    """How the report and the figures name a predictor's rows."""
    return {"ground-truth": "ground-truth foresight (reference)", "nerf": "NeRF map"}.get(
        predictor, predictor
    )


def _verdict(ok: bool) -> str:
    return "**yes**" if ok else "**no**"


def _torch_kernels(machine):
    """'; torch V, C CPU kernels' when the summary records them (older ones do not)."""
    if "torch_cpu_capability" not in machine:
        return ""
    return f"; torch {machine['torch']}, {machine['torch_cpu_capability']} CPU kernels"


def _mapping_note(P, plan):
    """How the NeRF rows mapped online (when the summary records it and there are NeRF rows)."""
    if P != "nerf" or "mapping" not in plan:
        return ""
    why = (
        " (inside the tick that adds the keyframe, not on a thread racing the loop)"
        if plan["mapping"] == "inline"
        else ""
    )
    return f"The NeRF rows map online with `mapping = {plan['mapping']}`{why}. "


def _predictors(s: Summary) -> Tuple[str, List[str]]:
    """The predictor of the 'ours' rows and the rows' predictors (ours first)."""
    P = s["predictor"]
    return P, ([P] if P == "ground-truth" else [P, "ground-truth"])


def _table(rows: Sequence[Sequence[Any]], header: Sequence[str]) -> str:
    return "\n".join(markdown_table(header, rows)) + "\n"


def _row_cbf(st, key, p, extra=()):
    """One closed-loop table row (`HEAD`'s columns, then `extra` metrics)."""
    g = st[key][p]
    r = [
        p,
        f"{g['runs'] - g['collisions']}/{g['runs']}",
        f"{g['passed_through']}/{g['runs']}",
        fmt(g["min_true_depth_m"]),
        fmt(g["min_true_clearance_m"]),
        fmt(g.get("first_intervention_true_depth")),
        fmt(g["max_intervention"], 2),
        fmt(g["mean_intervention"], 3),
        fmt(g.get("max_intervention_beyond_1m"), 2),
        fmt(g["infeasible_steps"], 0),
    ]
    for k in extra:
        r.append(fmt(g.get(k), 2))
    return r


HEAD = [
    "predictor",
    "no collision",
    "went through a surface",
    "min true depth (m)",
    "min true clearance (m)",
    "true depth at 1st intervention (m)",
    "max ||u-u0||",
    "mean ||u-u0||",
    "max ||u-u0|| while > 1 m",
    "infeasible steps",
]


def header_section(s: Summary) -> List[str]:
    """Title, how the report was made, the protocol and the rows' legend."""
    P, preds = _predictors(s)
    plan = s["plan"]
    L: List[str] = []
    add = L.append
    add("# NeRF-CBF paper experiments: measured here vs the paper's claims\n")
    add(
        f"Generated by `python -m diagrams.paper_experiments{' --quick' if s['quick'] else ''} "
        f"--predictor {P} --seed {s['seed']}` in {s['wall_seconds']:.0f} s wall-clock on "
        f"{s['machine']['cpus']} CPU cores ({s['machine']['processor']}, "
        f"{s['machine']['platform']}{_torch_kernels(s['machine'])}); no GPU.\n"
    )
    if s["quick"]:
        add(
            "> **Quick mode**: one short run of each setting "
            f"({plan['duration']:g} s instead of 10 s, 1 run instead of 5, NeRF-Navigation "
            f"with {plan['nav']['first_iterations']}/{plan['nav']['replan_iterations']} "
            "iterations). Numbers check the pipeline, not the paper.\n"
        )
    if P == "ground-truth":
        add(
            "> **Predictor: ground-truth foresight** (the true room rendered by Drake at the "
            "candidate poses, the true pose as state estimate). The NeRF predictor was not "
            "used for these rows, so every 'ours' row below is the upper bound a learned map "
            "is measured against, not the paper's NeRF-in-the-loop result.\n"
        )
    add(
        "Protocol (paper Section V-A): start about 2.5 m from a wall, facing it "
        f"(start pose {np.round(s['start_pose'], 3).tolist()} [x, y, z, yaw]); nominal straight "
        "at the wall, 1 m/s (single integrator) or 1 m/s² (double integrator); "
        f"{plan['duration']:g} s at 10 Hz; {plan['runs']} runs per setting, seeds "
        f"{s['seed']}..{s['seed'] + plan['runs'] - 1}; run k perturbs the start by "
        f"N(0, {s['start_jitter_m']} m) in x, y and N(0, {s['start_jitter_deg']}°) in yaw "
        "and seeds the CBF's candidates. "
        + _mapping_note(P, plan)
        + "Candidates ~ N(0, I) in batches of 10 (5 of the first "
        "batch on the segment nominal -> brake). Values are 'mean [min, max]' over runs. "
        "**All distances are ground truth**: *true min depth* is the minimum of Drake's true "
        "depth image at 120x68 (the paper's d_min), *true clearance* is the exact Euclidean "
        "distance from the 5 cm body sphere to the room mesh. *Went through a surface* counts "
        "runs whose straight path between two logged positions crosses a mesh triangle (the "
        "robot tunnelled through a wall between steps; after that the true depth can read the "
        "10 m far range, nothing in view). A run *collides* when the body sphere swept along the "
        "straight path between consecutive logged states touches the mesh (exact "
        "segment-to-mesh distance <= the radius; going through a surface is one such case); "
        "'no collision' counts the others.\n"
    )
    add("Rows: " + ", ".join(f"`{p}` = {label(p)}" for p in preds) + ".\n")
    add(
        "The runs are a campaign suite (`nerfcbf_drake/experiments/plan.py`, `paper_suite`: "
        f"one part per setting, family `{s['family']}`), run and stored by the campaign "
        f"engine: [{s['suite']}]({s['suite']}) has one row per part and links each part's "
        "report; each part's `results.parquet` holds a row per run and `episodes/<id>/` its "
        "log.csv and metrics.json. The tables below are computed from those rows and logs.\n"
    )
    return L


def single_integrator_section(s: Summary) -> List[str]:
    """1. Single integrator, visual CBF (Fig. 3, 4a)."""
    P, preds = _predictors(s)
    st = s["settings"]
    L: List[str] = []
    add = L.append
    add("## 1. Single integrator, visual CBF (Fig. 3, Fig. 4a)\n")
    add(f"*Paper:* {PAPER['si']}\n")
    add(_table([_row_cbf(st, "si-cbf", p) for p in preds], HEAD))
    g = st["si-cbf"][P]
    fi = g.get("first_intervention_true_depth")
    add(
        f"*Measured ({P}):* {g['runs'] - g['collisions']}/{g['runs']} runs without collision; "
        f"the first intervention came at a true min depth of {fmt(fi)} m (paper: ~0.25 m); the "
        f"robot stopped with a true min depth of {fmt(g['min_true_depth_m'])} m "
        f"(d_c = 0.1 m).\n"
    )
    add("![Fig. 4a](figures/fig4a_single_cbf.png)\n")
    add("![Fig. 3](figures/fig3_render_strip.png)\n")
    if s.get("video"):
        add(
            f"Video of run 0: [{s['video']}]({s['video']}) (depth | RGB with the CBF bar, "
            "ground-truth renders at 480x272, one frame per control step).\n"
        )
    return L


def double_integrator_section(s: Summary) -> List[str]:
    """2. Double integrator, visual CBF, beta = 1 (Fig. 5a)."""
    P, preds = _predictors(s)
    st = s["settings"]
    L: List[str] = []
    add = L.append
    add("## 2. Double integrator, visual CBF, β = 1 (Fig. 5a)\n")
    add(f"*Paper:* {PAPER['di']}\n")
    add(
        _table(
            [_row_cbf(st, "di-cbf", p, ("max_speed", "final_speed")) for p in preds],
            HEAD + ["max speed (m/s)", "final speed (m/s)"],
        )
    )
    g = st["di-cbf"][P]
    add(
        f"*Measured ({P}):* {g['runs'] - g['collisions']}/{g['runs']} without collision; "
        f"first intervention at true min depth {fmt(g.get('first_intervention_true_depth'))} m "
        f"and h = {fmt(g.get('first_intervention_h'))} m (the barrier d_c - depth + β·speed "
        "with β = 1 s; the step is unsafe when the predicted h exceeds α·h, so the filter "
        "can act while h is still well below 0); min true depth "
        f"{fmt(g['min_true_depth_m'])} m; peak speed "
        f"{fmt(g.get('max_speed'), 2)} m/s, final speed {fmt(g.get('final_speed'), 3)} m/s.\n"
    )
    add("![Fig. 5a](figures/fig5a_double_cbf.png)\n")
    return L


def _nav_method(nav):
    """The reimplementation's cost, initialisation and iteration counts, from the plan."""
    L: List[str] = []
    add = L.append
    add(
        "Reimplementation (`nerfcbf_drake/baselines/nerf_navigation.py`, DESIGN.md §7): every "
        "0.1 s, Adam "
        f"(lr {nav['learning_rate']:g}) over the commands of a {nav['horizon_s']:g} s horizon of "
        "the plant's own dynamics, cost = "
        f"{nav['w_track']:g}·Σ||u_k - u0||² (stay near the human's command) + "
        f"{nav['w_effort']:g}·Σ||u_k||² (effort) + {nav['w_collision']:.0e}·Σ_k mean_j "
        "σ(body point j at step k)²·||v_k||, body points "
        f"{'x'.join(map(str, nav['body_points']))} in a "
        f"{' x '.join(f'{v:g}' for v in nav['body_box'])} m box; first plan from an A* path "
        f"on a {nav['astar_cell']:g} m occupancy grid (σ > {nav['occupancy_density']:g} /m, "
        f"inflated {nav['astar_inflate']:g} m) towards the nominal horizon's end; "
        f"**{nav['first_iterations']} iterations for the first plan and "
        f"{nav['replan_iterations']} per replan** (published: {PUBLISHED_FIRST_ITERATIONS} and "
        f"{PUBLISHED_REPLAN_ITERATIONS}; scaled down so the runs fit the time budget; their "
        "cost at the published counts is in the runtime table). Density: the map's own for "
        "the NeRF row, the true mesh's density (exact distances, β = "
        f"{DENSITY_BETA * 100:g} cm) for the reference row. No safety fallback (the method has "
        "none).\n"
    )
    return L


def _nav_plant(s, key, dyn):
    """One plant's NeRF-Navigation table, first-plan costs and measured sentence."""
    P, preds = _predictors(s)
    st = s["settings"]
    nav = s["plan"]["nav"]
    L: List[str] = []
    add = L.append
    extra = ("max_speed", "final_speed") if dyn == "double" else ()
    add(f"**{dyn} integrator**\n")
    add(
        _table(
            [
                _row_cbf(st, key, p, extra)
                + [fmt(s["nav_plan_ms"][key][p], 0), fmt(s["nav_first_plan_ms"][key][p], 0)]
                for p in preds
            ],
            HEAD
            + (["max speed (m/s)", "final speed (m/s)"] if extra else [])
            + ["ms per replan", "ms first plan"],
        )
    )
    for p in preds:
        c0, c1 = s["nav_first_cost"][key][p]
        add(
            f"- `{p}`: first-plan cost {c0:.4g} -> {c1:.4g} over "
            f"{nav['first_iterations']} iterations."
        )
    add("")
    g = st[key][P]
    gc = st["si-cbf" if dyn == "single" else "di-cbf"][P]
    add(
        f"*Measured ({P}):* {g['runs'] - g['collisions']}/{g['runs']} without collision "
        f"({g['passed_through']} went through a surface; "
        f"CBF: {gc['runs'] - gc['collisions']}/{gc['runs']}); first intervention at t = "
        f"{fmt(g.get('first_intervention_t'), 1)} s; max intervention while the "
        f"wall is more than 1 m away {fmt(g.get('max_intervention_beyond_1m'), 2)} (CBF: "
        f"{fmt(gc.get('max_intervention_beyond_1m'), 2)}); min true depth "
        f"{fmt(g['min_true_depth_m'])} m (CBF: {fmt(gc['min_true_depth_m'])} m).\n"
    )
    return L


def _nav_published(s: Summary) -> List[str]:
    """The one run per plant at the published iteration counts (full runs only)."""
    st = s["settings"]
    plan = s["plan"]
    L: List[str] = []
    add = L.append
    pub = [k for k in ("nav-published-single", "nav-published-double") if k in st]
    if pub:
        add(
            f"**At the published iteration counts** ({PUBLISHED_FIRST_ITERATIONS} first, "
            f"{PUBLISHED_REPLAN_ITERATIONS} per replan), one run (seed {s['seed']}) per plant, "
            f"ground-truth density, {plan['published_nav_run_s']:g} s: does the scaled-down "
            "count change the outcome?\n"
        )
        add(
            _table(
                [
                    [k.split("-")[-1]]
                    + _row_cbf(st, k, "ground-truth")[1:]
                    + [fmt(st[k]["ground-truth"]["median_step_ms"], 0)]
                    for k in pub
                ],
                ["plant"] + HEAD[1:] + ["median ms per step"],
            )
        )
    return L


def nerf_navigation_section(s: Summary) -> List[str]:
    """3. The NeRF-Navigation baseline (Fig. 4b, 5b)."""
    L = [
        "## 3. NeRF-Navigation baseline (Fig. 4b, Fig. 5b)\n",
        f"*Paper:* {PAPER['nav_si']} {PAPER['nav_di']}\n",
    ]
    L += _nav_method(s["plan"]["nav"])
    for key, dyn in (("nav-si", "single"), ("nav-di", "double")):
        L += _nav_plant(s, key, dyn)
    L += _nav_published(s)
    L += [
        "![Fig. 4b](figures/fig4b_single_nerf_nav.png)\n",
        "![Fig. 5b](figures/fig5b_double_nerf_nav.png)\n",
    ]
    return L


def _runtime_rows(r, p):
    """The runtime table's rows of predictor `p` (its `measure_runtime` entry `r`)."""
    rows = [
        [
            f"visual CBF, nominal safe ({r['nominal_safe_candidates']} image)",
            p,
            f"{r['nominal_safe']['median_ms']:.1f} / {r['nominal_safe']['p95_ms']:.1f}",
            "10",
        ],
        [
            f"visual CBF, 10-candidate batch ({r['batch_10_candidates']} images)",
            p,
            f"{r['batch_10']['median_ms']:.1f} / {r['batch_10']['p95_ms']:.1f}",
            "95",
        ],
        [
            "one predicted 120x68 depth image",
            p,
            f"{r['render_1']['median_ms']:.1f} / {r['render_1']['p95_ms']:.1f}",
            "-",
        ],
    ]
    for dyn in ("single", "double"):
        e = r[f"nerf_nav_{dyn}"]
        rows.append(
            [
                f"NeRF-Navigation {dyn}: replan, {e['replan_iterations']} it (ours)",
                p,
                f"{e['replan_median_ms']:.0f}",
                "-",
            ]
        )
        rows.append(
            [
                f"NeRF-Navigation {dyn}: first plan, {e['first_iterations']} it (ours)",
                p,
                f"{e['first_plan_ms']:.0f}",
                "-",
            ]
        )
        if "published_first_plan_ms" in e:
            rows.append(
                [
                    f"NeRF-Navigation {dyn}: first plan, "
                    f"{e['published_first_iterations']} it, 2 s horizon",
                    p,
                    f"{e['published_first_plan_ms']:.0f}",
                    "> 80000",
                ]
            )
            rows.append(
                [
                    f"NeRF-Navigation {dyn}: replan, "
                    f"{e['published_replan_iterations']} it, 2 s horizon",
                    p,
                    f"{e['published_replan_ms']:.0f}",
                    "-",
                ]
            )
    return rows


def _loop_times(s: Summary) -> List[str]:
    """In-loop step times: by images per step (si_cbf), then per setting."""
    P, preds = _predictors(s)
    st = s["settings"]
    L: List[str] = []
    add = L.append
    for p in preds:
        loop = s["loop_step_ms"].get(p, {})
        for what, k in (("1 image (nominal certified)", "1"), ("11 images (one batch)", "11")):
            if k in loop:
                add(
                    f"- in-loop `si-cbf` [{p}], steps that rendered {what}: median "
                    f"{loop[k]['median']:.1f} ms, p95 {loop[k]['p95']:.1f} ms over "
                    f"{loop[k]['n']} steps."
                )
    for key in ("si-cbf", "nav-si", "nav-di"):
        for p in preds:
            g = st[key][p]
            add(
                f"- in-loop `{key}` [{p}]: median {fmt(g['median_step_ms'], 1)} ms, p95 "
                f"{fmt(g['p95_step_ms'], 1)} ms, max {fmt(g['max_step_ms'], 1)} ms per step."
            )
    return L


def runtime_section(s: Summary) -> List[str]:
    """4. Runtime on this machine beside the paper's."""
    P, preds = _predictors(s)
    rows = [row for p in preds for row in _runtime_rows(s["runtime"][p], p)]
    L = [
        "## 4. Runtime on this machine (paper: RTX 3090 desktop)\n",
        f"*Paper:* {PAPER['runtime']}\n",
        _table(rows, ["what", "predictor", "ms (median / p95)", "paper ms"]),
    ]
    L += _loop_times(s)
    L.append(
        "\nThe paper's NeRF-Navigation time is per trajectory with its own NeRF on a GPU; "
        "ours queries a dense SDF grid's density (trilinear, ~5k-10k points per cost "
        "evaluation) on the CPU, which is far cheaper than a NeRF MLP, so the gap to the "
        "paper's > 80 s says little about the method and much about the density model.\n"
    )
    return L


def sweep_verdicts(s: Summary) -> Dict[str, Any]:
    """The sweeps' claims, checked: d_c met within 0.05 m, alpha orders the interventions."""
    dc_gap = [abs(r["min_true_depth_m"]["mean"] - r["value"]) for r in s["dc_sweep"]]
    a = {r["value"]: r["max_intervention"]["mean"] for r in s["alpha_sweep"]}
    jump = {r["value"]: r["max_intervention_jump"]["mean"] for r in s["alpha_sweep"]}
    alphas = sorted(a)
    pairs = list(zip(alphas, alphas[1:]))
    tol = 1e-6
    return {
        "dc_ok": all(g <= 0.05 for g in dc_gap),
        "dc_worst": max(dc_gap),
        "alphas": alphas,
        "max_intervention": a,
        "jump": jump,
        "alpha_ok": all(a[x] > a[y] + tol for x, y in pairs),  # strictly.
        "alpha_tied": all(abs(a[x] - a[y]) <= tol for x, y in pairs),
        "jump_ok": all(jump[x] > jump[y] + tol for x, y in pairs),
    }


def sweeps_section(s: Summary) -> List[str]:
    """5. The d_c and alpha sweeps, single integrator (Fig. 6)."""
    P = s["predictor"]
    L: List[str] = []
    add = L.append
    add("## 5. Parameter sweeps, single integrator (Fig. 6)\n")
    add(f"*Paper:* {PAPER['dc_sweep']} {PAPER['alpha_sweep']}\n")
    for rows_key, name in (("dc_sweep", "d_c (α = 0.5)"), ("alpha_sweep", "α (d_c = 0.1 m)")):
        rows = []
        for r in s[rows_key]:
            row = [
                f"{r['value']:g}",
                f"{r['runs'] - r['collisions']}/{r['runs']}",
                fmt(r["mean_intervention"]),
                fmt(r["max_intervention"], 2),
                fmt(r["max_intervention_jump"], 2),
                fmt(r["min_true_depth_m"]),
                fmt(r["min_true_clearance_m"]),
            ]
            if rows_key == "dc_sweep":
                row.append(f"{r['min_true_depth_m']['mean'] - r['value']:+.3f}")
            ref = r.get("reference")
            if ref is not None:
                row.append(f"{fmt(ref['max_intervention'], 2)} / {fmt(ref['min_true_depth_m'])}")
            rows.append(row)
        header = [
            name,
            "no collision",
            "mean ||u-u0||",
            "max ||u-u0||",
            "max step-to-step rise of ||u-u0||",
            "min true depth (m)",
            "min true clearance (m)",
        ]
        if rows_key == "dc_sweep":
            header.append("min depth - d_c (m)")
        if P != "ground-truth":
            header.append("ground truth: max ||u-u0|| / min depth")
        add(f"**{name}** (predictor {P})\n")
        add(_table(rows, header))
    v = sweep_verdicts(s)
    a, jump, alphas = v["max_intervention"], v["jump"], v["alphas"]
    add(
        f"*Measured:* min true depth within 0.05 m of d_c for every d_c: {_verdict(v['dc_ok'])} "
        f"(largest |min depth - d_c| = {v['dc_worst']:.3f} m). Max intervention by α: "
        f"{', '.join(f'α={x:g}: {a[x]:.3f}' for x in alphas)}; strictly decreasing with α as "
        f"the paper says: {_verdict(v['alpha_ok'])}."
    )
    if v["alpha_tied"]:
        add(
            " All three are equal: in every setting the robot ends parked in front of the "
            "wall with u = 0 while the nominal still asks for 1 m/s, so the maximum "
            "intervention is ||u0|| = 1 whatever α is; the paper's metric cannot separate α "
            "here."
        )
    add(
        f" The sharpness of the braking the paper's explanation is about (largest rise of "
        f"||u-u0|| in one step): {', '.join(f'α={x:g}: {jump[x]:.3f}' for x in alphas)}; "
        f"strictly decreasing with α: {_verdict(v['jump_ok'])}.\n"
    )
    add("![Fig. 6](figures/fig6_sweeps.png)\n")
    return L


def density_cbf_section(s: Summary) -> List[str]:
    """6. The density-CBF ablation and the density slices (Fig. 7)."""
    L: List[str] = []
    add = L.append
    add("## 6. Ablation: density CBF h = d_c + σ(x̂) (Fig. 7)\n")
    add(f"*Paper:* {PAPER['density']}\n")
    add(_density_meaning(s))
    add(_density_table(s))
    add(
        "How a run can go through the wall: the barrier is evaluated only at the robot's "
        "positions, 0.1 m apart at 1 m/s, while the density rises within a centimetre or two "
        "of a surface; a candidate whose next position lies beyond a single-surface wall, "
        "where the density is low again (nothing is there, in the true scene or in a map that "
        "never saw behind the wall), is certified safe.\n"
    )
    add("![Fig. 7a](figures/fig7a_density_cbf.png)\n")
    add("Density slices (log scale):\n")
    add(
        _table(
            [
                [d["title"], f"{d['max']:.3g}", f"{d['p99']:.3g}", f"{d['median']:.3g}"]
                for d in s["density_slices"]
            ],
            ["slice", "max σ (1/m)", "99th pct", "median"],
        )
    )
    add("![Fig. 7b](figures/fig7b_density_slice.png)\n")
    return L


def _density_meaning(s: Summary) -> str:
    """What the densities and the paper's d_c values mean here, and why the last row."""
    return (
        "Our densities use the learned map's conversion σ = (1/β)·sigmoid(-sdf/β) with "
        f"β = {s['density_beta'] * 100:g} cm (`nerf.field`; the reference row applies it to "
        "the true "
        f"mesh's exact distances): {0.5 / DENSITY_BETA:.1f} /m on a surface, "
        f"{1 / DENSITY_BETA:.1f} /m deep inside, ~(1/β)·exp(-d/β) at a distance d outside, "
        f"and {density_at_distance(s['density_truncation']):.1e} /m beyond the "
        f"{s['density_truncation'] * 100:g} cm SDF truncation. The paper's "
        "d_c values already lie inside this range, so they are used unscaled; note what they "
        "mean here: the barrier's zero level sits where σ = -d_c, "
        + ", ".join(f"{distance_at_density(-dc) * 100:.2f} cm" for dc in PAPER_DENSITY_DC)
        + " from the surface for d_c = -20, -30, -40, inside the 5 cm body radius, so the "
        "robot's body reaches the wall before the barrier can object. The last row (ours, not "
        f"the paper's) sets d_c = -σ({s['density_margin_m']:.2f} m) = "
        f"{s['density_margin_dc']:.3g} /m, the density "
        f"{(s['density_margin_m'] - BODY_RADIUS) * 100:.1f} cm beyond the body radius (at "
        "most 10 cm, 5 β, or as far as the truncation allows), to test whether the failure "
        "lies in the density or in the choice of d_c.\n"
    )


def _density_table(s: Summary) -> str:
    """The density CBF's runs: one row per d_c and predictor."""
    _, preds = _predictors(s)
    st = s["settings"]
    rows = []
    for dc in s["density_dcs"]:
        key = density_part(dc)
        for p in preds:
            g = st[key][p]
            rows.append(
                [
                    f"{dc:.3g}" + ("" if dc in PAPER_DENSITY_DC else " (ours)"),
                    p,
                    f"{g['runs'] - g['collisions']}/{g['runs']}",
                    f"{g['passed_through']}/{g['runs']}",
                    fmt(g["min_true_depth_m"]),
                    fmt(g["min_true_clearance_m"]),
                    fmt(g.get("first_intervention_true_depth")),
                    fmt(g["max_intervention"], 2),
                    fmt(g["infeasible_steps"], 0),
                ]
            )
    return _table(
        rows,
        [
            "d_c (1/m)",
            "predictor",
            "no collision",
            "went through a surface",
            "min true depth (m)",
            "min true clearance (m)",
            "true depth at 1st intervention (m)",
            "max ||u-u0||",
            "infeasible steps",
        ],
    )


def checklist_section(s: Summary) -> List[str]:
    """The reproduction checklist: the paper's claims that the numbers above confirm or not."""
    P = s["predictor"]
    st = s["settings"]
    v = sweep_verdicts(s)
    L: List[str] = []
    add = L.append
    add("## Reproduction checklist (computed from the numbers above)\n")
    checks = []
    for key, name in (("si-cbf", "single"), ("di-cbf", "double")):
        g = st[key][P]
        checks.append(
            (
                f"{name} integrator, CBF: no collision in {g['runs']}/{g['runs']} runs",
                g["collisions"] == 0,
            )
        )
    fi = st["si-cbf"][P].get("first_intervention_true_depth")
    checks.append(
        (
            "single integrator: no intervention until within ~0.25-0.5 m of the wall "
            f"(first at {fmt(fi)} m)",
            fi is not None and fi["n"] > 0 and fi["max"] <= 0.5 + 1e-9,
        )
    )
    checks.append(
        (
            f"d_c sweep: min true depth within 0.05 m of d_c (worst {v['dc_worst']:.3f} m)",
            v["dc_ok"],
        )
    )
    checks.append(
        (
            "α sweep: max intervention strictly ordered as the paper says"
            + (" (tied: all equal ||u0||, see section 5)" if v["alpha_tied"] else ""),
            v["alpha_ok"],
        )
    )
    checks.append(
        (
            "α sweep: largest one-step rise of the intervention strictly ordered "
            "(smaller α brakes more sharply)",
            v["jump_ok"],
        )
    )
    add("\n".join(f"- [{'x' if ok else ' '}] {text}" for text, ok in checks) + "\n")
    add(
        "NeRF-Navigation and density-CBF rows are reported as measured above, whatever they show.\n"
    )
    return L


def run_time_section(s: Summary) -> List[str]:
    """How long each part of the run took."""
    L: List[str] = []
    add = L.append
    add("## Run time of this report\n")
    add(
        "Per part of the suite: the sum of its episodes' wall seconds (as the campaign rows "
        "record them; with --workers they overlap); then the runtime table and the figures.\n"
    )
    add(_table([[k, f"{v:.1f}"] for k, v in s["section_seconds"].items()], ["section", "seconds"]))
    return L


REPORT_SECTIONS = (
    header_section,
    single_integrator_section,
    double_integrator_section,
    nerf_navigation_section,
    runtime_section,
    sweeps_section,
    density_cbf_section,
    checklist_section,
    run_time_section,
)


def write_report(s: Summary) -> str:
    """REPORT.md text from a `paper.run_all` summary: the sections' lines, in order."""
    return "\n".join(line for section in REPORT_SECTIONS for line in section(s))
