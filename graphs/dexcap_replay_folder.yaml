# Plays a folder recorded by the DexCap code release (frame_0/, frame_1/, ... each with
# color_image.jpg, depth_image.png, pose.txt, pose_2.txt, pose_3.txt and the glove joint tables)
# into the graph at DexCap's 60 Hz, so existing data runs through the same nodes as a live capture.
#
# Outputs of `recording`: chest, left_wrist, right_wrist (dexflow.Pose.v1, frame `world`),
# left_hand, right_hand (dexflow.HandJoints.v1), rgbd (dexflow.RgbdHeader.v1[u8]: colour rgb8, then
# depth u16 mm when the frame has a depth PNG). The recording has no timestamps: every sample of a
# frame carries the tick time at which it was played. The end of the recording ends the node
# cleanly (or, with `loop: true`, playback starts over).
#
# `path` is resolved against the directory `dexflow run` is started in (run this file from the
# workspace root); an absolute path works from anywhere. The sample in graphs/data/dexcap_sample/ is
# 6 frames of 64x36 written by the test helper in operators/tests/dexcap_recording.rs (regenerate:
# cargo test -p dexflow-operators --test dexcap_recording -- --ignored write_graph_sample).
# For a real recording: set `path`, delete width, height and intrinsics (the defaults are DexCap's
# 1280x720 and its L515 intrinsics fx 898.2010, fy 897.8667, cx 657.4981, cy 364.3095), and choose
# `loop`. `first_frame` / `last_frame` (inclusive, the i of frame_<i>) play a part of it.
#
#   dexflow run graphs/dexcap_replay_folder.yaml --for 5s
graph: dexcap-replay-folder
description: replay of a DexCap recording folder (here a tiny sample)
nodes:
  recording:
    operator: capture.dexcap_recording
    rate_hz: 60
    config:
      path: graphs/data/dexcap_sample
      loop: true
      width: 64
      height: 36
      # DexCap's intrinsics scaled by 1/20 with the images.
      intrinsics: { fx: 44.910050, fy: 44.893335, cx: 32.874905, cy: 18.215475 }
      # Which file is which T265: DexCap's mapping (its README), here written out; it is the default.
      pose_files: { chest: pose.txt, left_wrist: pose_2.txt, right_wrist: pose_3.txt }
      # Frames decoded ahead of the 60 Hz step by the operator's prefetch thread.
      prefetch_frames: 4
  chest:
    operator: diag.pose_sink
    inputs: { pose: recording/chest }
  left_wrist:
    operator: diag.pose_sink
    inputs: { pose: recording/left_wrist }
  right_wrist:
    operator: diag.pose_sink
    inputs: { pose: recording/right_wrist }
