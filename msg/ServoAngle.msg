Header header   # stamp: the instant at which the servo shaft is at `angle`
float32 angle   # radians about the servo axis, right-hand rule; 0 = centre of the sweep
