"""Classical (non-learned) estimates: the template baseline, and later rigid ICP and convex SfT."""
