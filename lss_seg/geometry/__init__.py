"""Camera geometry of the lift: image augmentation as an explicit 2-D affine, frustum -> ego."""
