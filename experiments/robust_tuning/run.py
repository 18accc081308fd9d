"""Robust tuning of the Delphin2 depth/pitch MPC: robustness maps, pitch weight, tuning assistant.

Three studies (all tank tests: depth step 0 → 1 m from the surface, nominal controller model,
varied real vehicle):

1. maps: the onboard controller over buoyancy × mass, and the paper's 6-state controller over
   Np × R̄ with the paper's cases marked;
2. pitch weight: separate Q on depth and pitch (q_depth = 1, q_pitch swept), 120 s runs — does
   the final pitch converge, and what does it cost in depth overshoot?
3. tuning assistant: candidate onboard tunings (Np, R̄, q_pitch) screened by their unconstrained
   closed-loop poles on the uncertain set, all simulated on it, assessed against the spec
   (overshoot ≤ 5 %, settling ≤ 20 s, no rate-limit chatter, stable for buoyancy ±50 % and mass
   ±20 %), Pareto plot; the best tuning against the flown one (Np = 100, R̄ = 12).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mpc_casadi.delphin2.paper_study import DEFAULT_WEIGHTS
from mpc_casadi.studies import Study, run_study
from mpc_casadi.studies.maps import plot_maps
from mpc_casadi.studies.tuning import TuningSpec, assess, pareto_front, plot_pareto, screen_by_poles

HERE = Path(__file__).parent
FLOWN = {"Np": 100, "r": 12.0, "q_pitch": 1.0}


def _run(study: Study, out: Path, scheduler: str | None):
    res = run_study(study, out / study.name, scheduler=scheduler, progress=True)
    print(res.summary())
    return res


def maps(out: Path, scheduler: str | None, quick: bool) -> dict:
    bs = [0.5, 0.75, 1.0, 1.25, 1.5] if quick else list(np.round(np.linspace(0.5, 1.5, 9), 4))
    ms = [0.8, 1.0, 1.2] if quick else [0.8, 0.9, 1.0, 1.1, 1.2]
    onboard = _run(
        Study(name="map_onboard", preset="onboard",
              grid={"buoyancy_scale": [float(b) for b in bs], "mass_scale": ms}),
        out, scheduler,
    )
    plot_maps(onboard.table, "buoyancy_scale", "mass_scale", out / "map_onboard_plant.png",
              marks={"flown vehicle": (1.0, 1.0)}, xlabel="net buoyancy × nominal (5 N up)",
              ylabel="mass, added mass and inertia × nominal",
              title="Onboard MPC (Np = 100, R̄ = 12, 4-state model) on a varied vehicle")
    weights = [1.25, 12.0] if quick else list(DEFAULT_WEIGHTS)
    paper = _run(
        Study(name="map_paper", preset="paper",
              grid={"Np": [25, 50, 75, 100], "r": [float(w) for w in weights]}),
        out, scheduler,
    )
    t = paper.table.assign(log_r=np.log10(paper.table["r"]))
    plot_maps(t, "log_r", "Np", out / "map_paper_tuning.png",
              marks={"Fig. 2 (Np 50, R̄ 1.25)": (np.log10(1.25), 50),
                     "R̄ 12 at Np 100": (np.log10(12.0), 100)},
              xlabel="log10 R̄", ylabel="Np",
              title="Paper's 6-state MPC on the nominal vehicle (Np × R̄)")
    o = onboard.table
    return {
        "onboard_cases": len(o),
        "onboard_stable": int(o["stable"].fillna(False).sum()),
        "onboard_overshoot_range": [float(o["overshoot_pct"].min()),
                                    float(o["overshoot_pct"].max())],
        "onboard_settling_range": [float(o["settling_s"].min()), float(o["settling_s"].max())],
        "onboard_unstable_points": o.loc[~o["stable"].fillna(False).astype(bool),
                                         ["buoyancy_scale", "mass_scale"]].values.tolist(),
        "paper_stable": paper.table.loc[paper.table["stable"].fillna(False).astype(bool),
                                        ["Np", "r"]].values.tolist(),
    }


def pitch_weight(out: Path, scheduler: str | None, quick: bool) -> dict:
    qs = [0.3, 1.0, 10.0] if quick else [0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0]
    res = _run(
        Study(name="pitch_weight", preset="onboard", grid={"q_pitch": qs},
              scenario={"duration": 120.0, "setpoints": [[0.0, 1.0, 0.0], [60.0, 1.0, 0.0]]}),
        out, scheduler,
    )
    t = res.table.sort_values("q_pitch")
    cols = ["q_pitch", "overshoot_pct", "settling_s", "final_pitch_deg", "seg1_final_pitch_deg",
            "max_pitch_deg", "seg1_final_depth_m", "at_limit_pct"]
    print(t[cols].to_string(index=False))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].semilogx(t["q_pitch"], t["overshoot_pct"], "o-")
    ax[0].set_xlabel("pitch weight q_pitch (q_depth = 1)")
    ax[0].set_ylabel("depth overshoot [% of step]")
    ax[0].grid(alpha=0.3)
    ax[1].semilogx(t["q_pitch"], t["final_pitch_deg"], "o-", label="at 60 s")
    ax[1].semilogx(t["q_pitch"], t["seg1_final_pitch_deg"], "s--", label="at 120 s")
    ax[1].axhline(0.0, color="k", lw=0.8)
    ax[1].set_xlabel("pitch weight q_pitch (q_depth = 1)")
    ax[1].set_ylabel("pitch [deg]")
    ax[1].legend()
    ax[1].grid(alpha=0.3)
    fig.suptitle("Onboard MPC (Np = 100, R̄ = 12): separate depth and pitch weights, 0 → 1 m")
    fig.tight_layout()
    fig.savefig(out / "pitch_weight.png", dpi=120)
    plt.close(fig)
    return {"rows": t[cols].to_dict(orient="records")}


def assistant(out: Path, scheduler: str | None, quick: bool) -> dict:
    spec = TuningSpec()
    nps = [60, 100] if quick else [80, 100, 140, 200]
    rs = [3.0, 12.0] if quick else [6.0, 12.0, 24.0, 48.0]
    qs = [1.0, 5.0]
    cands = [{"Np": n, "r": r, "q_pitch": q} for n in nps for r in rs for q in qs]
    plants = spec.plant_set()
    screen = screen_by_poles(cands, plants)
    screen.to_csv(out / "pole_screen.csv", index=False)
    # simulate every candidate (not only the survivors) to check what the screen discards
    res = _run(
        Study(name="tuning_assistant", preset="onboard", points=cands,
              grid={"buoyancy_scale": sorted({p["buoyancy_scale"] for p in plants}),
                    "mass_scale": sorted({p["mass_scale"] for p in plants})}),
        out, scheduler,
    )
    a = assess(res.table, spec, keys=["Np", "r", "q_pitch"])
    a = a.merge(screen, on=["Np", "r", "q_pitch"])
    a["pareto"] = False
    finite = a["all_stable"].to_numpy(bool)
    a.loc[finite, "pareto"] = pareto_front(a[finite], ("worst_settling_s", "worst_overshoot_pct"))
    a.to_csv(out / "assessment.csv", index=False)
    ok = a[a["meets_spec"]].sort_values(["worst_settling_s", "worst_overshoot_pct"])
    best = ok.iloc[0].to_dict() if len(ok) else None
    if best is None:  # nothing meets the spec: the most robust compromise on the front
        front = a[a["pareto"]].assign(
            score=lambda d: d["worst_overshoot_pct"] / spec.max_overshoot_pct
            + d["worst_settling_s"] / spec.max_settling_s
        )
        best = front.sort_values("score").iloc[0].to_dict() if len(front) else None
    flown = a[(a["Np"] == FLOWN["Np"]) & np.isclose(a["r"], FLOWN["r"])
              & np.isclose(a["q_pitch"], FLOWN["q_pitch"])]
    highlight = {"flown (Np 100, R̄ 12)": FLOWN}
    if best is not None:
        highlight["best"] = {k: best[k] for k in ("Np", "r", "q_pitch")}
    plot_pareto(a, out / "pareto.png", spec, highlight=highlight,
                title="Onboard tunings over buoyancy ×0.5–1.5 and mass ×0.8–1.2 (9 plants)")
    screened_out = a[~a["pole_stable"]]
    cols = ["Np", "r", "q_pitch", "worst_radius", "pole_stable", "worst_overshoot_pct",
            "worst_settling_s", "all_stable", "worst_rate_reversals", "worst_final_pitch_deg",
            "meets_spec", "pareto"]
    print(a[cols].sort_values(["Np", "r", "q_pitch"]).to_string(index=False))
    return {
        "candidates": len(cands),
        "plants": len(plants),
        "pole_discarded": int((~a["pole_stable"]).sum()),
        "pole_discarded_but_simulated_stable": int(screened_out["all_stable"].sum()),
        "pole_kept_but_simulated_unstable": int((a["pole_stable"] & ~a["all_stable"]).sum()),
        "meet_spec": int(a["meets_spec"].sum()),
        "best": best,
        "flown": flown[cols].iloc[0].to_dict() if len(flown) else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=HERE / "results")
    ap.add_argument("--quick", action="store_true", help="small grids (smoke test)")
    ap.add_argument("--scheduler", default=None, help="as mpc-casadi sweep --scheduler")
    ap.add_argument("--parts", default="maps,pitch,assistant")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {}
    for part in args.parts.split(","):
        fn = {"maps": maps, "pitch": pitch_weight, "assistant": assistant}[part]
        summary[part] = fn(args.out, args.scheduler, args.quick)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    print(json.dumps(summary, indent=2, default=float))


if __name__ == "__main__":
    main()
