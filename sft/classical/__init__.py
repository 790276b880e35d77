"""Classical (non-learned) estimates: the template baseline, rigid and ARAP ICP, convex SfT, texture
matches, and flat-fold starts from them (`folds`)."""
