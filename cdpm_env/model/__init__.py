"""The mechanism as designed and its physics: geometry, kinematics (Eq. 1-11, 19), cables, statics, friction."""
