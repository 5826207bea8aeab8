# The hardware station of the paper's setup: two UR5e arms with PSYONIC Ability Hands (right and
# left) and one Intel RealSense watching the workspace. Edit the hosts, serial ports, camera serial
# number and the calibration X_WC for your lab, put the object at objects[0].X_WO_initial (the
# tracker's first guess), then:
#   vitadrake run --scenario diagrams/hardware.yaml --duration 60 --output session1
#   vitadrake replay session1/session.mcap
# Nothing moves: allow_motion is false, so only read-only traffic reaches the arms (RTDE receive)
# and the hands (read-only commands, which keep the hand in API mode).
random_seed: 0
duration_s: 60.0
robots:
  - name: right
    arm: models/arms/ur5e.yaml
    hand: models/hands/ability_hand_right.yaml
    X_WB: {translation: [0.0, 0.0, 0.0]}
  - name: left
    arm: models/arms/ur5e.yaml
    hand: models/hands/ability_hand_left.yaml
    X_WB: {translation: [0.0, 0.9, 0.0], rotation: !Rpy {deg: [0, 0, 180]}}
objects:
  - name: mug
    description: models/objects/mug/mug.yaml
    X_WO_initial: {translation: [0.5, 0.2, 0.0476]}
backbone:
  name: depth_tracker
estimator:
  period_s: 0.03333333333333333   # the camera's 30 Hz
  feasibility: {contact_threshold_m: 0.01}
  # The table top's height in W: repaired and held poses are kept above it (remove the line if the
  # objects do not rest on a horizontal table, or W is not level).
  refiner: {support_plane_z_m: 0.0}
hardware:
  allow_motion: false
  virtual: false
  arms:
    - {robot: right, host: 192.168.1.101, frequency_hz: 500.0}
    - {robot: left, host: 192.168.1.102, frequency_hz: 500.0}
  hands:
    - {robot: right, serial_port: /dev/serial/by-id/usb-FTDI_FT232R_USB_UART_PSYONIC_RIGHT-if00-port0, baud: 460800}
    - {robot: left, serial_port: /dev/serial/by-id/usb-FTDI_FT232R_USB_UART_PSYONIC_LEFT-if00-port0, baud: 460800}
  camera:
    serial_number: ""          # "" = the first RealSense found; or playback_file: recording.bag
    width: 640
    height: 480
    fps: 30.0
    # The color camera's optical frame in W (+z forward), from your hand-eye calibration.
    X_WC:
      translation: [0.95, -0.15, 0.45]
      rotation: !Rpy {deg: [-121.55, 0.0, 52.13]}
  log: {enabled: true, flush_interval_s: 1.0}
  status_period_s: 1.0
  meshcat_host: localhost
