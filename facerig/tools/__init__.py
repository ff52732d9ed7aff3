"""User-facing test tools behind `facerig send` and `facerig tap`."""
