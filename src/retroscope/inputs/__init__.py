"""The instrument's own controls and sensors above the devices: joystick, focus encoder, buttons, motor power."""
