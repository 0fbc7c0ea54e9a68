"""The detector's child process (MediaPipe's face mesh and its selfie segmentation): run by the
detector's own Python, never imported.

MediaPipe 0.10.14 needs numpy 2 and bpy 5.0.1 needs numpy < 2, so the detector runs in a virtual
environment of its own (``diffhead landmarks --install-detector``) and this file is its whole
program: it imports only numpy and mediapipe, nothing of diffhead.

Protocol on stdin / stdout (binary, little-endian), one request at a time:

- request: ``uint32 height, uint32 width, uint32 task`` then ``height * width * 3`` bytes of RGB
  (row-major); a height of 0 ends the process. ``task`` 0: the face mesh; 1: the selfie
  segmentation (its model loads at the first such request);
- face mesh reply: ``uint32 count`` (0: no face found) then ``count * 3`` float64: each
  landmark's ``(x, y, z)`` in MediaPipe's normalised image coordinates (x, y in [0, 1] across
  the image's edges; z relative depth);
- selfie reply: ``uint32 count`` (``height * width``) then ``count`` bytes: each pixel's
  probability of being the person, times 255, rounded.

The C++ libraries under MediaPipe log to file descriptors 1 and 2; the replies go to a duplicate of
the original stdout, and descriptor 1 is pointed at stderr, so no log line can corrupt a reply.
"""

import os
import struct
import sys


def main() -> int:
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    import numpy as np
    from mediapipe.python.solutions import face_mesh

    requests = sys.stdin.buffer
    # static images: every request is detected from scratch (no tracking between requests);
    # refine_landmarks adds the iris points 468-477, as the landmark ControlNet's annotator does
    mesh = face_mesh.FaceMesh(static_image_mode=True, max_num_faces=1, refine_landmarks=True)
    replies.write(b"DHFM")  # ready: the model loaded
    replies.flush()
    selfie = None
    while True:
        header = requests.read(12)
        if len(header) < 12:
            return 0
        height, width, task = struct.unpack("<III", header)
        if height == 0:
            return 0
        data = requests.read(height * width * 3)
        if len(data) < height * width * 3:
            return 1
        image = np.frombuffer(data, np.uint8).reshape(height, width, 3)
        if task == 1:
            if selfie is None:
                from mediapipe.python.solutions import selfie_segmentation

                # the general model (256 x 256 input), not the landscape one
                selfie = selfie_segmentation.SelfieSegmentation(model_selection=0)
            mask = selfie.process(np.ascontiguousarray(image)).segmentation_mask
            probability = (np.clip(mask, 0, 1) * 255 + 0.5).astype(np.uint8)
            replies.write(struct.pack("<I", probability.size) + probability.tobytes())
            replies.flush()
            continue
        found = mesh.process(np.ascontiguousarray(image)).multi_face_landmarks
        if not found:
            replies.write(struct.pack("<I", 0))
        else:
            points = np.array([(p.x, p.y, p.z) for p in found[0].landmark], "<f8")
            replies.write(struct.pack("<I", len(points)) + points.tobytes())
        replies.flush()


if __name__ == "__main__":
    sys.exit(main())
