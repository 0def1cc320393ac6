# Student success by the number of angles the teacher scores when it labels a scene (the paper's table
# "student-angles-sampled": 1, 2, 4, ..., 64 of the 64 grid), teacher trained on all labels.
#   ablations sweep experiments/angles_sampled.yaml
name: angles_sampled
description: >
  One teacher (all human labels); pseudo-labels from K angles sampled uniformly from the 64 grid for
  K = 1 ... 64; one student per K, judged by the affordance proxy.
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
    grid: {angles_sampled: [1, 2, 4, 8, 16, 32, 64]}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
summary: [pseudo_labels, student]
