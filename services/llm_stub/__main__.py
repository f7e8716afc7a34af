from services.llm_stub.server import main

main()
