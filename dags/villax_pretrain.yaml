# The paper's pretraining pipeline (villa-X Table 5 mixture) over the real datasets.
# Pass where the sources live; every ingest node reads one dataset:
#   villax dag run dags/villax_pretrain.yaml --workdir W --param root=/data/villax-store \
#     --param oxe=/data/oxe --param agibot=/data/agibot_world_beta --param ego4d=/data/ego4d \
#     --param epic_kitchens=/data/EPIC-KITCHENS --param ssv2=/data/20bn-something-something-v2 \
#     --param human_video=/data/human
# oxe holds <dataset>/<version>/ as on gs://gresearch/robotics; human_video holds <dataset_id>/ folders
# with a manifest.csv (path,start,end,caption) for the generic human sets.
# Use --until NODE to run a part (e.g. --until ingest_bridge), and --address to join a Ray cluster.
name: villax_pretrain
description: "villa-X pretraining data pipeline - ingest all sources -> quality -> villax_pretrain mixture -> LAM (paper config) -> labels"
params:
  root: null
  oxe: null
  agibot: null
  ego4d: null
  epic_kitchens: null
  ssv2: null
  human_video: null
  lam_steps: 100000
  label_set: villax_pretrain
nodes:
  ingest_fractal20220817_data:
    stage: ingest
    params: {dataset: fractal20220817_data, source: "${oxe}/fractal20220817_data", root: "${root}"}
  ingest_kuka:
    stage: ingest
    params: {dataset: kuka, source: "${oxe}/kuka", root: "${root}"}
  ingest_bridge:
    stage: ingest
    params: {dataset: bridge, source: "${oxe}/bridge", root: "${root}"}
  ingest_taco_play:
    stage: ingest
    params: {dataset: taco_play, source: "${oxe}/taco_play", root: "${root}"}
  ingest_jaco_play:
    stage: ingest
    params: {dataset: jaco_play, source: "${oxe}/jaco_play", root: "${root}"}
  ingest_berkeley_autolab_ur5:
    stage: ingest
    params: {dataset: berkeley_autolab_ur5, source: "${oxe}/berkeley_autolab_ur5", root: "${root}"}
  ingest_language_table:
    stage: ingest
    params: {dataset: language_table, source: "${oxe}/language_table", root: "${root}"}
  ingest_stanford_hydra:
    stage: ingest
    params: {dataset: stanford_hydra_dataset_converted_externally_to_rlds, source: "${oxe}/stanford_hydra_dataset_converted_externally_to_rlds", root: "${root}"}
  ingest_nyu_franka_play:
    stage: ingest
    params: {dataset: nyu_franka_play_dataset_converted_externally_to_rlds, source: "${oxe}/nyu_franka_play_dataset_converted_externally_to_rlds", root: "${root}"}
  ingest_furniture_bench:
    stage: ingest
    params: {dataset: furniture_bench_dataset_converted_externally_to_rlds, source: "${oxe}/furniture_bench_dataset_converted_externally_to_rlds", root: "${root}"}
  ingest_austin_sailor:
    stage: ingest
    params: {dataset: austin_sailor_dataset_converted_externally_to_rlds, source: "${oxe}/austin_sailor_dataset_converted_externally_to_rlds", root: "${root}"}
  ingest_austin_sirius:
    stage: ingest
    params: {dataset: austin_sirius_dataset_converted_externally_to_rlds, source: "${oxe}/austin_sirius_dataset_converted_externally_to_rlds", root: "${root}"}
  ingest_bc_z:
    stage: ingest
    params: {dataset: bc_z, source: "${oxe}/bc_z", root: "${root}"}
  ingest_dlr_edan_shared_control:
    stage: ingest
    params: {dataset: dlr_edan_shared_control_converted_externally_to_rlds, source: "${oxe}/dlr_edan_shared_control_converted_externally_to_rlds", root: "${root}"}
  ingest_cmu_stretch:
    stage: ingest
    params: {dataset: cmu_stretch, source: "${oxe}/cmu_stretch", root: "${root}"}
  ingest_fmb:
    stage: ingest
    params: {dataset: fmb, source: "${oxe}/fmb", root: "${root}"}
  ingest_dobbe:
    stage: ingest
    params: {dataset: dobbe, source: "${oxe}/dobbe", root: "${root}"}
  ingest_droid:
    stage: ingest
    params: {dataset: droid, source: "${oxe}/droid", root: "${root}"}
  ingest_agibot:
    stage: ingest
    params: {dataset: agibot_world_beta, source: "${agibot}", root: "${root}"}
  ingest_ego4d:
    stage: ingest
    params: {dataset: ego4d, source: "${ego4d}", root: "${root}"}
  ingest_epic_kitchens:
    stage: ingest
    params: {dataset: epic_kitchens_100, source: "${epic_kitchens}", root: "${root}"}
  ingest_ssv2:
    stage: ingest
    params: {dataset: something_something_v2, source: "${ssv2}", root: "${root}"}
  ingest_egopat3d:
    stage: ingest
    params: {dataset: egopat3d, source: "${human_video}/egopat3d", root: "${root}"}
  ingest_egtea_gaze_plus:
    stage: ingest
    params: {dataset: egtea_gaze_plus, source: "${human_video}/egtea_gaze_plus", root: "${root}"}
  ingest_ho_cap:
    stage: ingest
    params: {dataset: ho_cap, source: "${human_video}/ho_cap", root: "${root}"}
  ingest_hoi4d:
    stage: ingest
    params: {dataset: hoi4d, source: "${human_video}/hoi4d", root: "${root}"}
  ingest_holoassist:
    stage: ingest
    params: {dataset: holoassist, source: "${human_video}/holoassist", root: "${root}"}
  ingest_rh20t:
    stage: ingest
    params: {dataset: rh20t, source: "${human_video}/rh20t", root: "${root}"}
  quality:
    stage: quality
    inputs: [ingest_fractal20220817_data, ingest_kuka, ingest_bridge, ingest_taco_play, ingest_jaco_play, ingest_berkeley_autolab_ur5, ingest_language_table, ingest_stanford_hydra, ingest_nyu_franka_play, ingest_furniture_bench, ingest_austin_sailor, ingest_austin_sirius, ingest_bc_z, ingest_dlr_edan_shared_control, ingest_cmu_stretch, ingest_fmb, ingest_dobbe, ingest_droid, ingest_agibot, ingest_ego4d, ingest_epic_kitchens, ingest_ssv2, ingest_egopat3d, ingest_egtea_gaze_plus, ingest_ho_cap, ingest_hoi4d, ingest_holoassist, ingest_rh20t]
    params: {root: "${root}"}
  mixture:
    stage: mixture
    inputs: [quality]
    params: {spec: "builtin:villax_pretrain", root: "${root}"}
  train_lam:
    stage: lam_train
    inputs: [mixture]
    params: {root: "${root}", mixture: villax_pretrain, preset: paper, steps: "${lam_steps}", batch_size: 64, warmup_steps: 2000, checkpoint_every: 1000, out: "${root}/lam/villax_pretrain"}
  label:
    stage: label
    inputs: [train_lam]
    params: {root: "${root}", checkpoint: "${root}/lam/villax_pretrain/final", label_set: "${label_set}", mode: exact}
