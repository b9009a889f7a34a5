# Pilot variant: the chosen design with the first action also checked against every scan return
# (stop where the next step would touch one), as config/rosbot_xl.yaml runs the robot.
shield:
  check_scan_returns: true
