"""Human-hand landmarks to Allegro joint targets with mink IK (wrist → arm, fingers → hand). Standalone: it takes a
MuJoCo model and does not import ``collect``. Not implemented yet (issue #5)."""
