from services.robot.process import main

main()
