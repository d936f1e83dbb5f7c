"""The paper's comparative study: hand classifiers compared on the same MediaPipe detections.

`base` holds the interface (`HandMethod.classify(frame_rgb, hand) -> (label, score)`), `render` the pure image
helpers (skeleton drawing, hand crop, skin segmentation), `compared` the five methods, `nets` the torch networks
(training extra only), `data` the shared samples (photos, range frames). `bench/compare_methods.py` trains and
scores them; docs/comparison.md reports the result.
"""

from offline.methods.base import Hand, HandMethod, HandSample, make_sample

__all__ = ["Hand", "HandMethod", "HandSample", "make_sample"]
