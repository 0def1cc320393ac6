# Student success by the number of teacher labels taken per scene, top-n with a proximity ban (the
# paper's table "student-topn", n = 1 ... 4), plus the paper's open question: the scene's labels drawn
# by the teacher's score of each (weighting: teacher_score) instead of uniformly.
# The students train as the authors' released code trains top-n: one of the scene's n labels per step,
# so every n gets the same gradient steps and only the labels differ. Training on every label every
# epoch instead (n times the steps of top-1) is top_n_every_label.yaml. The released code also trains a
# top-n student 30 x n epochs and its n = 2 label mask returns the top-1 grasp in about half the scenes
# (PAPER-NOTES.md); neither is followed here: every n trains the same steps on its own n labels.
# Judged by the proxy and, as the primary measurement, by paired simulated picks on 1 000 banked bin
# states (stage judged): n = 1 against every n, and teacher-score against uniform drawing at each n.
#   ablations sweep experiments/top_n.yaml
name: top_n
description: >
  One teacher (all human labels); pseudo-labels top-n for n = 1 ... 4 (16 of 64 angles); students
  trained on one of the scene's labels per step, drawn uniformly (the paper) or by teacher score; judged
  by paired simulated picks on a bank of bin states and by the affordance proxy.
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
  student_weighted:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
    params: {weighting: teacher_score, label_draw: one_per_scene}
    # With one label per scene, weighting within the scene changes nothing: it would repeat student's run.
    exclude: [{top_n: 1}]
  bank:
    step: grasping.studies:bank_states
    params: {n_states: 1000, stride: 3}
    resources: {cpus: 1, actors: auto}
  judged:
    step: grasping.studies:evaluate_in_sim
    needs: [proxy, bank]
    gather: [student, student_weighted]
    params:
      mode: bank
      models: [student, student_weighted]
      score_with_proxy: true
      # the paper's finding: n = 1 is best (each difference reads first - second)
      pairs:
        - [student:top_n:1, student:top_n:2]
        - [student:top_n:1, student:top_n:3]
        - [student:top_n:1, student:top_n:4]
        - [student_weighted:top_n:2, student:top_n:2]
        - [student_weighted:top_n:3, student:top_n:3]
        - [student_weighted:top_n:4, student:top_n:4]
    resources: {cpus: 1, actors: auto}
summary: [pseudo_labels, student, student_weighted, judged]
