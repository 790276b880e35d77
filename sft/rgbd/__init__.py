"""Real RGB-D input: what a RealSense, Kinect or ZED camera gives, turned into an :class:`~sft.Observation`.

- :mod:`sft.rgbd.io`: colour, 16-bit depth and intrinsics files as cameras write them; depth
  registered to colour; implausible depth units caught.
- :mod:`sft.rgbd.clean`: flying pixels, speckle and small holes (OpenCV).
- :mod:`sft.rgbd.align`: the depth-to-colour registration checked against the cloth (its heights
  against its colours) and a small misregistration undone.
- :mod:`sft.rgbd.scene`: the table plane (Open3D RANSAC), the cloth as the cluster above it (DBSCAN)
  that matches the template's size, the world frame from the plane, the cloth's scale.
- :mod:`sft.rgbd.prepare`: all of the above, then a crop around the cloth at the working image size.
- :mod:`sft.rgbd.posed`: the cloth's mask of a posed observation given without one (the table
  plane from the pose or RANSAC, then the scene analysis's segmentation).
- :mod:`sft.rgbd.focal`: the focal length checked against the template texture's metric distances.
- :mod:`sft.rgbd.sensor`: a simulated depth sensor (noise, quantization, holes, flying pixels, a
  table and a distractor in view) for examples, tests and the robustness benchmark; its scene is
  built in :mod:`sft.rgbd.sensor_scene`, its depth degraded in :mod:`sft.rgbd.sensor_noise`.
"""
