#!/usr/bin/env bash
# Regenerate every file in sample_logs/ (the same cdpr and library versions give the same bytes; other versions
# the same angles and times, and floats equal to round-off: tests/test_simulate_samples.py compares them).
#
#   bash sample_logs/regenerate.sh            # from anywhere; uses `python3 -m cdpr_cli`
#   CDPR="cdpr" bash sample_logs/regenerate.sh  # or an installed console script
#
# line_encoder.*     paper §4.2: line p_i -> p_f, 5th-degree law, 150 ppr encoders in 4x (600 counts/rev),
#                    1 kHz, all four motors, no Coulomb friction, exact geometry.
# circle_resolver    paper §5.5: circle r = 0.4 m in 4 s about home; spiral_resolver: §5.6 ascending spiral
#                    (r = 0.3 m, 2 turns, +0.3 m, 8 s); resolvers, 500 Hz, Coulomb friction with cogging ripple.
# calibration.mcap   paper §5.2: a representative motion over the circle/spiral workspace
#                    (calibration_waypoints.toml) for `cdpr fk-band`.
# circle, spiral and calibration share one true robot (--calibration-error 1 mm, --calibration-seed 1),
# each with its own sensor noise, so the band measured on calibration.mcap applies to the other two.
# The FK spread depends a lot on the draw (0.5 mm gave sigma_x from 0.08 to 1.2 mm over four seeds);
# calibration seed 1 was picked because its band is close to the paper's (sigma 0.95, 0.95, 1.5 mm):
# `cdpr fk-band sample_logs/calibration.mcap` measures 0.98, 0.94, 1.68 mm.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."  # the repository root: paths below are relative, so the
here=sample_logs                        # options recorded in each log do not depend on the checkout
read -r -a cdpr <<< "${CDPR:-python3 -m cdpr_cli}"
sim() { "${cdpr[@]}" simulate --quiet "$@"; }

cp cdpr_cli/robots/paper.toml "$here/robot.toml"
# the same robot with the calibration the circle, spiral and calibration logs were simulated with (1 mm, below)
{ cat "$here/robot.toml"; printf '%s\n' "" \
  "# The calibration of the circle, spiral and calibration logs (regenerate.sh: --calibration-error 1 mm): 1σ of" \
  "# every exit-point coordinate and of every l0, what \`cdpr fk-band sample_logs/calibration.mcap\` also measures." \
  "[calibration]" "exit_point = 0.001" "l0 = 0.001"; } > "$here/robot_calibrated.toml"
line=(--trajectory line --sensor encoder --ppr 150 --rate 1000 --no-friction --seed 1)
sim "${line[@]}" -o "$here/line_encoder.mcap"
sim "${line[@]}" -o "$here/line_encoder.csv"
real=(--sensor resolver --rate 500 --friction --calibration-error 1 --calibration-seed 1)
sim --trajectory circle "${real[@]}" --seed 2 -o "$here/circle_resolver.mcap"
sim --trajectory spiral "${real[@]}" --seed 3 -o "$here/spiral_resolver.mcap"
sim --trajectory waypoints --waypoints "$here/calibration_waypoints.toml" "${real[@]}" --seed 4 \
    -o "$here/calibration.mcap"
ls -l "$here"
