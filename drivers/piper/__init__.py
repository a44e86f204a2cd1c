"""AgileX Piper: CAN codec, python-can driver, simulated firmware and kinematics."""
