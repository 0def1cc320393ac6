# Beyond the paper: the students of angles_sampled.yaml at the two ends of its grid (1 and 64 angles)
# judged by picks in the pybullet cell instead of the affordance proxy, each pick also scored by the
# proxy. Whether the proxy's flat curve over angles sampled (experiments/README.md) is the students' or
# the proxy's: a proxy blind to grasp angle cannot see what more angles add. The students are the
# angles-sampled study's trials, reused.
#   ablations sweep experiments/angles_sampled_sim.yaml
name: angles_sampled_sim
description: >
  The 1-angle and 64-angle students of the angles-sampled study, each judged by 2 000 simulated picks
  (16 angles, argmax, 95% Wilson intervals) with the proxy's verdict on every pick.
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
    grid: {angles_sampled: [1, 64]}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  evaluate:
    step: grasping.studies:evaluate_in_sim
    needs: [student, proxy]
    params: {picks: 2000, models: [student], record_episodes: 1, score_with_proxy: true}
summary: [student, evaluate]
