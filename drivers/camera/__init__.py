"""Overhead-camera pose source (paper §VI) on OpenCV ArUco markers.

Ground markers at known world positions (``layout.py``) give the image → ground-plane
homography (``homography.py``); one marker on the robot gives its pose (``detector.py``);
``sources.py`` reads a live device, a video file or a folder of images on a capture thread and
implements :class:`drivers.pose_source.PoseSource`; ``record.py`` saves sessions.

OpenCV is the optional extra ``omniball[camera]``. Importing this package, ``layout`` and
``homography`` never imports ``cv2``; the other modules import it when first used and raise
:class:`drivers.camera.errors.OpenCVMissing` (one line: ``pip install omniball[camera]``)
when it is not installed.
"""
