# Teacher vs student by the fraction of human labels the teacher learns from (the paper's appendix table
# "teacher-student" and the teacher-student figure), scored by the affordance proxy (EMA, alpha 0.8) and,
# as the primary measurement, by paired simulated picks: every teacher and student picks once from each
# of the same 1 000 banked bin states (stage judged). Its pairs: student vs teacher at every fraction,
# and the paper's 10-fold claim, the student at f against the teacher at 10 f.
#   ablations sweep experiments/label_fraction.yaml              (cpu scale, about an hour on 2 cores)
#   ablations sweep experiments/label_fraction.yaml --scale paper
# The data, proxy and the 0.2 / 1.0 teachers are shared (reused, not retrained) with the other studies.
name: label_fraction
description: >
  Teacher trained on a fraction of the 2 000 human-like labelled picks, student trained on the teacher's
  argmax pseudo-labels (16 of 64 angles, top-1) over all 4 000 training scenes; both judged by the
  affordance proxy on the human-labelled validation scenes.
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
    grid: {label_fraction: [0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0]}
  pseudo_labels:
    step: grasping.studies:pseudo_label
    needs: [data, teacher]
    params: {angles_sampled: 16, top_n: 1}
  student:
    step: grasping.studies:train_student
    needs: [data, proxy, teacher, pseudo_labels]
  maps:
    step: grasping.studies:affordance_maps
    needs: [data, teacher, student]
    # each student's and its teacher's maps on the same validation scenes, for the report to draw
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
        - [student:label_fraction:0.01, teacher:label_fraction:0.01]
        - [student:label_fraction:0.02, teacher:label_fraction:0.02]
        - [student:label_fraction:0.05, teacher:label_fraction:0.05]
        - [student:label_fraction:0.1, teacher:label_fraction:0.1]
        - [student:label_fraction:0.2, teacher:label_fraction:0.2]
        - [student:label_fraction:0.5, teacher:label_fraction:0.5]
        - [student:label_fraction:1, teacher:label_fraction:1]
        - [student:label_fraction:0.01, teacher:label_fraction:0.1]
        - [student:label_fraction:0.02, teacher:label_fraction:0.2]
        - [student:label_fraction:0.05, teacher:label_fraction:0.5]
        - [student:label_fraction:0.1, teacher:label_fraction:1]
    resources: {cpus: 1, actors: auto}
summary: [teacher, student, judged]
