from gpc_server.cli import main

main()
