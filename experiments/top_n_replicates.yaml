# A second run of every top_n.yaml student (replicate 1: another initialisation and draw of batches)
# on the very same teacher and pseudo-labels, which are reused from top_n.yaml: how much of the
# difference between the top-n students is training noise. About 25 min at cpu scale after top_n.yaml.
#   ablations sweep experiments/top_n_replicates.yaml
name: top_n_replicates
description: >
  Replicate 1 of the top-n students (one label per scene per step, uniform and teacher-score drawn) on
  top_n's teacher and pseudo-labels; judged by the proxy on the human-labelled validation scenes.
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
    params: {angles_sampled: 16}
    grid: {top_n: [1, 2, 3, 4]}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {label_draw: one_per_scene}
    grid: {replicate: [1]}
  student_weighted:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {weighting: teacher_score, label_draw: one_per_scene}
    grid: {replicate: [1]}
    # With one label per scene, weighting within the scene changes nothing: it would repeat student's run.
    exclude: [{top_n: 1}]
summary: [pseudo_labels, student, student_weighted]
