# Fast carry: the pick at speed, for the tactile-rate pose. The right UR5e + Ability Hand grasps the
# object from above, lifts it 18 cm and sweeps it 25 cm sideways in 0.4 s (0.6 m/s on average), while
# the 30 Hz camera of sim_pick watches. With estimator.tactile_period_s the estimator publishes
# X_WO_refined every 5 ms between camera frames; metrics.json's tactile_rate block compares its
# position error at every 5 ms step with holding the last camera frame's pose (hold_last_pe_mean_m).
# Run: vitadrake simulate --scenario diagrams/sim_fast_carry.yaml
random_seed: 0
duration_s: 3.0
robots:
  - name: right
    arm: models/arms/ur5e.yaml
    hand: models/hands/ability_hand_right.yaml
    X_WB: {translation: [0.0, 0.0, 0.0]}
objects:
  - name: camera
    description: models/objects/camera/camera.yaml
    # Each random_seed draws where the object stands: +-3 cm around (0.5, 0.2) on the table, turned by
    # up to +-20 degrees about the vertical.
    X_WO_initial:
      translation: !UniformVector {min: [0.47, 0.17, 0.0379], max: [0.53, 0.23, 0.0379]}
      rotation: !Rpy {deg: !UniformVector {min: [0, 0, -20], max: [0, 0, 20]}}
task:
  name: pick
  # The script compressed into 3 s: down in 1 s, close, lift 18 cm in 0.5 s, then 25 cm sideways in
  # 0.4 s (0.6 m/s on average, faster mid-carry), held for the last 0.2 s.
  parameters: {approach_s: 1.0, close_s: 0.4, lift_s: 0.5, carry_m: 0.25, carry_s: 0.4}
cameras:
  - name: camera0
    width: 320
    height: 240
    fps: 30.0
    focal: {y: 240.0}
    depth: true
    label: true
    clipping_near: 0.05
    clipping_far: 3.0
    z_near: 0.1
    z_far: 3.0
    X_PB:
      # Across the table from the robot's right, 60 cm above it, looking at the object: the hand
      # coming down from above covers the object's top and far side from here.
      translation: [0.2, 0.6, 0.5]
      rotation: !Rpy {deg: [-127.23, 0.0, -143.13]}
backbone:
  name: depth_tracker
estimator:
  # theta_c: the paper's 5 cm lets a pose 5 cm off pass the contact check; at 1 cm a pose whose taxels
  # float off its surface is refined.
  feasibility: {contact_threshold_m: 0.01}
  # The pose at the tactile rate: every 5 ms the taxels carry it with the hand and touch corrects it;
  # each camera frame's pose enters when it arrives (vitadrake/estimation/tactile_rate.py).
  tactile_period_s: 0.005
