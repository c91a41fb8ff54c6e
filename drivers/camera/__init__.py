"""Overhead-camera pose source (paper §VI) on OpenCV ArUco markers. See docs/camera.md.

``layout.py`` (where the markers are), ``detector.py`` + ``refine.py`` (markers and robot pose in
one frame), ``homography.py`` (image → ground plane, parallax), ``sources.py`` (device, video,
image folder, recorded session), ``capture.py`` (the capture thread, a
:class:`omniball.drivers.pose_source.PoseSource`), ``record.py`` (sessions), ``markers.py`` (printable
sheets), ``synth.py`` (synthetic frames for tests and benchmarks).

OpenCV is the optional extra ``omniball[camera]``. Importing any of these modules never imports
``cv2``; it is imported when first used (``opencv.py``), and its absence raises
:class:`omniball.drivers.camera.errors.OpenCVMissing` (one line: ``pip install omniball[camera]``).
"""
