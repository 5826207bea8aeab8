# Pick, occluded: sim_pick's grasp, lift and carry (2 s here) watched by a camera straight above the
# object. It sees the object on the table at the start; as the hand comes down over it the hand and
# the arm hide it, and again through the whole carry (the lifted object shows beside the palm for a
# moment). The DepthTracker loses it; the estimator holds the pose by touch (pose source
# held_by_touch) and reseeds the tracker from it.
# Run: vitadrake simulate --scenario diagrams/sim_pick_occluded.yaml
random_seed: 0
duration_s: 8.0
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
  parameters: {carry_s: 2.0}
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
      # 76 cm straight above the object's initial position, looking down.
      translation: [0.5, 0.2, 0.8]
      rotation: !Rpy {deg: [180.0, 0.0, -90.0]}
backbone:
  name: depth_tracker
estimator:
  # theta_c: the paper's 5 cm lets a pose 5 cm off pass the contact check; at 1 cm a pose whose taxels
  # float off its surface is refined.
  feasibility: {contact_threshold_m: 0.01}
