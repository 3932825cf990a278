"""`kambara calibrate`: the paper's dynamic sensor testing (section 5, docs/models.md section 4).

differentiator  the 4th-order Butterworth differentiator (causal and zero-phase) and Savitzky-Golay
kinematics      arm poses -> quaternions -> body rate and specific force at the sensor
lsq             least squares for bias and sensitivity (paper eq. 5.3), standard errors
drift           integration drift of accelerometer and gyro, TCM2 against the arm
plots           figures in the manner of the paper's figures 3-6
cli             the command
"""
