"""The 3D model: assembly from posed frames, quality metrics (accuracy, completeness), LAZ/PLY files."""
