# imupipe_msgs/Attitude: the attitude estimate of the imupipe DCM algorithm.
#
# World frame NWU (x north, y west, z up). The columns of the DCM are the
# world axes I, J, K expressed in body axes, so v_body = DCM * v_world.
# Fields the producer did not compute are NaN.
# header.stamp is the sample time (imupipe t_ns).

std_msgs/Header header

# DCM[r][c] row-major: dcm[3*r + c]
float64[9] dcm
# roll, pitch, yaw (deg), angle extraction formula 1
float64[3] angles
# roll, pitch, yaw (deg), angle extraction formula 2
float64[3] angles2
