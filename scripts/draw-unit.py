#!/usr/bin/env python3
"""Print a production unit drawn from the sweep's spread as a plant file (plant/units.py).

    python scripts/draw-unit.py [--seed 20261216] [--sample 0] [--name bench]

The body and sensor are sample ``--sample`` of the sweep seed ``--seed`` (bench.variants.draw),
taken at the bench's conditions: 25 degC (no temperature scaling) and a 12.0 V bench supply
(the temperature and supply draws are still made, so the other draws are sample i's own).
This is how plant/units/bench.toml was made, once; that file is frozen: it is not regenerated
when the spread changes.
"""

import argparse
import sys

from bench.variants import VariantSpace, draw

p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
p.add_argument("--seed", type=int, default=20261216)
p.add_argument("--sample", type=int, default=0)
p.add_argument("--name", default="bench")
a = p.parse_args()
at_bench = VariantSpace(temperature_C=(25.0, 25.0), supply_V=(12.0, 12.0))
v = draw(a.seed, a.sample, at_bench)
as_drawn = draw(a.seed, a.sample)             # the default space: what the sweep would run
out = sys.stdout
out.write("[plant]\n")
out.write(f'name = "{a.name}"\n')
for k, val in v.plant.items():
    out.write(f"{k} = {val!r}\n")
out.write("\n[drawn]\n")
out.write(f"sweep_seed = {a.seed}\nsample = {a.sample}\n")
out.write(f'space = "{at_bench.describe()}"\n')
out.write(f"temperature_C_as_drawn = {as_drawn.temperature_C!r}\n")
out.write(f"supply_V_as_drawn = {as_drawn.plant['supply_V']!r}\n")
out.write(f'noise_as_drawn = "{as_drawn.noise}"\n')
out.write(f"noise_level_deg_as_drawn = {as_drawn.noise_level_deg!r}\n")
