# The top-n study trained the other way: every one of the scene's n labels every epoch, so the n = 2
# student takes twice the gradient steps of the n = 1 student (n = 4: four times; about 1 h 40 min more
# than top_n.yaml at cpu scale). It tells the labels' quality from the training length when read
# beside top_n.yaml. Uniform (the paper) and teacher-score sampling; the uniform n = 1 student is
# label_fraction's at 1.0, reused.
#   ablations sweep experiments/top_n_every_label.yaml
name: top_n_every_label
description: >
  One teacher (all human labels); pseudo-labels top-n for n = 1 ... 4 (16 of 64 angles); students
  trained on every label each epoch, uniformly (the paper) or resampled by teacher score.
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
  student_weighted:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {weighting: teacher_score}
summary: [pseudo_labels, student, student_weighted]
