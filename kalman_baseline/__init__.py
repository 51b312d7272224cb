"""The 2012 thesis's pipeline, faithfully (numpy): quaternion AHRS EKF, fusion models, MonoSLAM.

Imports nothing from fgfusion, so it can be read next to the thesis. Internal units are the
thesis's (°/s bias states, rad angles); adapters in fgfusion.methods convert from SI.
"""
