from services.robot.service import main

main()
