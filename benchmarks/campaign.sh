#!/bin/bash
# The committed Monte Carlo campaigns (magfilter bench); run from the repo root.
#   main:    every scenario and shots from the process model, two noise levels, five methods, 3 seeds
#   layouts: the AFRL report's sensor-count comparison (6, 8, 10, 12 triaxial sensors) on the complex manoeuvre
set -e
magfilter bench --scenarios straight_yaw,complex_manoeuvre,sand_target,tumbling,process_model \
    --noise 0.001,0.01 --methods pointwise,ukf,rts,fixedlag,graph --seeds 3 --workers 2 \
    --out benchmarks/results/campaign.md
magfilter bench --scenarios complex_manoeuvre --layouts six,eight,ten,twelve --noise 0.001 \
    --methods pointwise,ukf,rts,graph --seeds 3 --workers 2 --out benchmarks/results/campaign_layouts.md
