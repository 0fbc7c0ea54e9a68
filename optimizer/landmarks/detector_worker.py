"""The face-mesh detector's child process: run by the detector's own Python, never imported.

MediaPipe 0.10.14 needs numpy 2 and bpy 5.0.1 needs numpy < 2, so the detector runs in a virtual
environment of its own (``diffhead landmarks --install-detector``) and this file is its whole
program: it imports only numpy and mediapipe, nothing of diffhead.

Protocol on stdin / stdout (binary, little-endian), one request at a time:

- request: ``uint32 height, uint32 width`` then ``height * width * 3`` bytes of RGB (row-major);
  a height of 0 ends the process;
- reply: ``uint32 count`` (0: no face found) then ``count * 3`` float64: each landmark's
  ``(x, y, z)`` in MediaPipe's normalised image coordinates (x, y in [0, 1] across the image's
  edges; z relative depth).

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
    while True:
        header = requests.read(8)
        if len(header) < 8:
            return 0
        height, width = struct.unpack("<II", header)
        if height == 0:
            return 0
        data = requests.read(height * width * 3)
        if len(data) < height * width * 3:
            return 1
        image = np.frombuffer(data, np.uint8).reshape(height, width, 3)
        found = mesh.process(np.ascontiguousarray(image)).multi_face_landmarks
        if not found:
            replies.write(struct.pack("<I", 0))
        else:
            points = np.array([(p.x, p.y, p.z) for p in found[0].landmark], "<f8")
            replies.write(struct.pack("<I", len(points)) + points.tobytes())
        replies.flush()


if __name__ == "__main__":
    sys.exit(main())
