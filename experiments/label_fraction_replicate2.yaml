# Replicate 2 of the decisive label fractions (0.05, 0.1, 1.0; the 10-fold pair 0.1/1.0): another labelled
# subset and initialisation for each teacher, its student following, on the dataset, proxy and bank of
# label_fraction_replicates.yaml (replicate 1) and label_fraction_decisive.yaml (replicate 0). A file of
# its own, not a second grid value of the replicates file, so that its judged stage picks with its own six
# models only (about 33 min here) and replicate 1's evaluation stays as it is. Two replicates cannot say
# how far retraining alone moves a model (up to 5.5 points between replicates 0 and 1, experiments/
# README.md); a third gives the spread beside the pooled difference.
#   ablations sweep experiments/label_fraction_replicate2.yaml
#   python experiments/pair_across.py --arm r0=label_fraction_decisive --arm r1=label_fraction_replicates \
#       --arm r2=label_fraction_replicate2 --pair student:label_fraction:0.1 teacher:label_fraction:0.1 ...
name: label_fraction_replicate2
description: >
  Replicate 2 of the teacher/student pair at label fractions 0.05, 0.1 and 1.0, on the dataset,
  proxy and bank of the label-fraction study; judged by paired simulated picks on the bank and by the
  affordance proxy.
scale: cpu
seeds: [0]
stages:
  data:
    step: grasping.studies:collect_sim_dataset
    params: {n_human: 2000, n_robot: 3000}
  proxy:
    step: grasping.studies:train_affordance
    needs: [data]
  teacher:
    step: grasping.studies:train_teacher
    needs: [data, proxy]
    grid: {label_fraction: [0.05, 0.1, 1.0], replicate: [2]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [teacher, student]
    params:
      mode: bank
      models: [teacher, student]
      score_with_proxy: true
      pairs:
        - [student:label_fraction:0.05:replicate:2, teacher:label_fraction:0.05:replicate:2]
        - [student:label_fraction:0.1:replicate:2, teacher:label_fraction:0.1:replicate:2]
        - [student:label_fraction:1:replicate:2, teacher:label_fraction:1:replicate:2]
        - [student:label_fraction:0.1:replicate:2, teacher:label_fraction:1:replicate:2]
    resources: {cpus: 1, actors: auto}
summary: [teacher, student, judged]
