# Teacher vs student by the fraction of human labels the teacher learns from (the paper's appendix table
# "teacher-student" and the teacher-student figure), scored by the affordance proxy (EMA, alpha 0.8).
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
summary: [teacher, student]
