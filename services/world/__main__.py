from services.world.service import main

main()
