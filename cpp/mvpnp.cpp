#include "mvpnp.h"
namespace mvpnp {
int version() { return 1; }
}
