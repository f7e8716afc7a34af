from crossllm.services.llm_stub.server import main

main()
