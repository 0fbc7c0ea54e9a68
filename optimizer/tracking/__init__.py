"""``diffhead track``: MediaPipe's face mesh tracked into a FLAME sequence (``docs/tracking.md``).

:mod:`.frames` reads the input (an image, a folder of images, a video), bounded; the detector
runs in its child process (:mod:`optimizer.landmarks.detector`); :mod:`.fit` fits the camera,
the neck, jaw and eye rotations and the expression of every frame (and the identity once) to
the detected points through a landmark embedding; :mod:`.run` ties them together and writes
the sequence ``.npz`` every part of diffhead reads.
"""
