"""A small parameter study with its figure: the onboard Delphin2 controller across plants.

`mpc_casadi.studies` sweeps tunings, plants, sensor noise and scenarios; every case is one
closed-loop run on the nonlinear vehicle, one row of a table (pandas) written to Parquet and a
CSV summary. Here a tiny robustness map, run serially in this process: the onboard controller
(Np = 100, R̄ = 12·I, nominal model) on vehicles whose net buoyancy is 0.5–1.5 × and whose mass
is 0.8–1.2 × the nominal, each diving 0 → 1 m (60 s runs). For big studies use a Dask scheduler
(`scheduler="local"` or `mpc-casadi sweep STUDY.toml`).

Run:  python examples/parameter_study.py [--out DIR]
      (default results/examples/parameter_study)
"""

import argparse
from pathlib import Path

from mpc_casadi.studies import Study, run_study
from mpc_casadi.studies.maps import plot_maps


def main(out: Path) -> None:
    """Run the example and write its files into ``out``."""
    study = Study(
        name="example_robustness",
        preset="onboard",  # the tuning as flown; the controller keeps the nominal model
        grid={"buoyancy_scale": [0.5, 1.0, 1.5], "mass_scale": [0.8, 1.0, 1.2]},
        scenario={"duration": 60.0, "setpoints": [[0.0, 1.0, 0.0]]},  # [t s, depth m, pitch °]
    )
    result = run_study(study, out, scheduler="serial", progress=False, resume=False)
    print(result.summary())
    table = result.table  # one row per case
    cols = ["buoyancy_scale", "mass_scale", "overshoot_pct", "settling_s", "stable",
            "final_pitch_deg", "limit_violations"]
    print(table[cols].to_string(index=False))

    worst = table.loc[table["overshoot_pct"].idxmax()]
    print(f"largest overshoot {worst['overshoot_pct']:.1f} % at buoyancy ×"
          f"{worst['buoyancy_scale']:g}, mass ×{worst['mass_scale']:g}")

    path = plot_maps(table, "buoyancy_scale", "mass_scale", out / "robustness_maps.png",
                     xlabel="net buoyancy [× nominal]", ylabel="mass [× nominal]",
                     marks={"nominal vehicle": (1.0, 1.0)},
                     title="onboard controller, 0 → 1 m dive")
    print(f"wrote {path}, {result.files['csv']} and the Parquet rows in {out}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/examples/parameter_study"))
    main(parser.parse_args().out)
