"""Motion data: rotations, skeletons and forward kinematics, BVH, the frame type every
source makes, coordinate conventions, the clip library, keyframe interpolation, the
humanoid map and the motion vector layout. Imports nothing else of the project."""
