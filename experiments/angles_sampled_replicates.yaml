# A second run of every angles_sampled.yaml student (replicate 1: another initialisation and draw of
# batches) on the very same teacher and pseudo-labels, reused from angles_sampled.yaml: how much of the
# difference between the students is training noise. About 25 min at cpu scale after angles_sampled.yaml.
#   ablations sweep experiments/angles_sampled_replicates.yaml
name: angles_sampled_replicates
description: >
  Replicate 1 of the angles-sampled students (K = 1 ... 64) on that study's teacher and pseudo-labels;
  judged by the proxy on the human-labelled validation scenes.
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
    params: {label_fraction: 1.0}
  label_sets:
    # One teacher pass for every label set of the angles and top-n studies: a scene's K angles are the
    # first K of one draw of 64 and top-n picks are greedy, so each (K, n) below is what its own
    # pseudo_label trial would give (the trial is shared by every study that names it the same way).
    step: grasping.studies:label_sets
    needs: [data, teacher]
    params: {angle_counts: [1, 2, 4, 8, 16, 32, 64], top_n: 4}
    resources: {cpus: 2}  # every later stage waits for it: its pool takes both cores of a laptop
  pseudo_labels:
    step: grasping.studies:select_pseudo_labels
    needs: [data, label_sets]
    params: {top_n: 1}
    grid: {angles_sampled: [1, 4, 16, 64]}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    grid: {replicate: [1]}
summary: [pseudo_labels, student]
