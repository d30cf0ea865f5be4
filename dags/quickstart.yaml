# The embedded default: generated sample data in two real source formats, every stage end to end.
#   villax dag run dags/quickstart.yaml --workdir W      (or simply: villax demo --workdir W)
name: quickstart
description: sample -> ingest (RLDS + egocentric MP4) -> quality -> mixture shards -> LAM training -> IDM labels
params:
  sample: ${workdir}/sample
  root: ${workdir}/root
  label_set: quickstart
  lam_steps: 40
nodes:
  sample:
    stage: sample
    params: {out: "${sample}"}
  ingest_rlds:
    stage: ingest
    inputs: [sample]
    params: {dataset: demo_rlds, source: "${sample}/rlds/demo_rlds/1.0.0", root: "${root}"}
  ingest_ego:
    stage: ingest
    inputs: [sample]
    params: {dataset: demo_ego, source: "${sample}/ego", root: "${root}"}
  quality:
    stage: quality
    inputs: [ingest_rlds, ingest_ego]
    params: {root: "${root}", datasets: [demo_rlds, demo_ego]}
  mixture:
    stage: mixture
    inputs: [quality]
    params: {spec: "builtin:quickstart", root: "${root}"}
  train_lam:
    stage: lam_train
    inputs: [mixture]
    params: {root: "${root}", mixture: quickstart, preset: tiny, steps: "${lam_steps}", out: "${root}/lam/quickstart"}
  label:
    stage: label
    inputs: [train_lam]
    params: {root: "${root}", checkpoint: "${root}/lam/quickstart/final", label_set: "${label_set}", mode: exact}
