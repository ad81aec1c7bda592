// An independent ROS 2 listener for tests/integrations/test_ros2_graph.py: eProsima Fast DDS (ROS 2's
// default middleware, Debian's libfastrtps), with the ROS 2 message layouts written here by
// hand from their .msg definitions, so nothing is shared with fencekit's own type code.
//
// usage: fastdds_listener DOMAIN [ADDRESS [PEER]] TOPIC=TYPE...
//   e.g. fastdds_listener 0 rt/fencekit/mode=std_msgs/msg/String
// TYPE is one of std_msgs/msg/String, std_msgs/msg/Int16, std_msgs/msg/Float64,
// std_msgs/msg/Header. Each sample is one JSON line on stdout:
//   {"t": <CLOCK_MONOTONIC s at receipt>, "topic": "...", "type": "...", "value": ...,
//    "encapsulation": <the payload's RTPS encapsulation id: 1 is plain CDR, little-endian>}
// and each match {"t": ..., "topic": "...", "matched": <current count>}.
// The participant uses UDPv4 only (no shared memory), on ADDRESS alone (default 127.0.0.1,
// loopback), with PEER (default ADDRESS) as its initial peer. It runs until stdin closes.

#include <fastcdr/Cdr.h>
#include <fastcdr/FastBuffer.h>
#include <fastdds/dds/domain/DomainParticipant.hpp>
#include <fastdds/dds/domain/DomainParticipantFactory.hpp>
#include <fastdds/dds/subscriber/DataReader.hpp>
#include <fastdds/dds/subscriber/DataReaderListener.hpp>
#include <fastdds/dds/subscriber/SampleInfo.hpp>
#include <fastdds/dds/subscriber/Subscriber.hpp>
#include <fastdds/dds/subscriber/qos/DataReaderQos.hpp>
#include <fastdds/dds/topic/TopicDataType.hpp>
#include <fastdds/dds/topic/TypeSupport.hpp>
#include <fastdds/rtps/transport/UDPv4TransportDescriptor.h>

#include <cstdint>
#include <cstdio>
#include <ctime>
#include <iostream>
#include <memory>
#include <mutex>
#include <sstream>
#include <string>
#include <vector>

using namespace eprosima::fastdds::dds;
using eprosima::fastrtps::rtps::InstanceHandle_t;
using eprosima::fastrtps::rtps::SerializedPayload_t;

static std::mutex out_mutex;

static double now_s() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static std::string json_text(const std::string& s) {
  std::string out = "\"";
  for (unsigned char c : s) {
    if (c == '"' || c == '\\') {
      out += '\\';
      out += static_cast<char>(c);
    } else if (c < 0x20) {
      char buf[8];
      std::snprintf(buf, sizeof buf, "\\u%04x", c);
      out += buf;
    } else {
      out += static_cast<char>(c);
    }
  }
  return out + "\"";
}

// What a sample decodes to: its value as JSON text, and the payload's encapsulation id.
struct Decoded {
  std::string value;
  int encapsulation = -1;
};
using Decoder = std::string (*)(eprosima::fastcdr::Cdr&);

// std_msgs/msg/String: string data
static std::string read_string(eprosima::fastcdr::Cdr& cdr) {
  std::string data;
  cdr >> data;
  return json_text(data);
}

// std_msgs/msg/Int16: int16 data
static std::string read_int16(eprosima::fastcdr::Cdr& cdr) {
  int16_t data;
  cdr >> data;
  return std::to_string(data);
}

// std_msgs/msg/Float64: float64 data
static std::string read_float64(eprosima::fastcdr::Cdr& cdr) {
  double data;
  cdr >> data;
  std::ostringstream s;
  s.precision(17);
  s << data;
  return s.str();
}

// std_msgs/msg/Header: builtin_interfaces/Time stamp (int32 sec, uint32 nanosec), string frame_id
static std::string read_header(eprosima::fastcdr::Cdr& cdr) {
  int32_t sec;
  uint32_t nanosec;
  std::string frame_id;
  cdr >> sec >> nanosec >> frame_id;
  return "{\"sec\": " + std::to_string(sec) + ", \"nanosec\": " + std::to_string(nanosec) +
         ", \"frame_id\": " + json_text(frame_id) + "}";
}

// A ROS 2 message type as rmw names it on DDS: pkg::msg::dds_::Type_.
class RosType : public TopicDataType {
 public:
  RosType(const std::string& dds_name, Decoder decode) : decode_(decode) {
    setName(dds_name.c_str());
    m_typeSize = 4 + 4096;  // encapsulation + the largest sample this test sends
    m_isGetKeyDefined = false;
  }
  bool serialize(void*, SerializedPayload_t*) override { return false; }  // never writes
  bool deserialize(SerializedPayload_t* payload, void* data) override {
    eprosima::fastcdr::FastBuffer buffer(reinterpret_cast<char*>(payload->data), payload->length);
    eprosima::fastcdr::Cdr cdr(buffer, eprosima::fastcdr::Cdr::DEFAULT_ENDIAN,
                               eprosima::fastcdr::Cdr::DDS_CDR);
    try {
      auto* decoded = static_cast<Decoded*>(data);
      decoded->encapsulation = payload->length >= 2 ? (payload->data[0] << 8) | payload->data[1] : -1;
      cdr.read_encapsulation();
      decoded->value = decode_(cdr);
    } catch (...) {
      return false;
    }
    return true;
  }
  std::function<uint32_t()> getSerializedSizeProvider(void*) override {
    return [this]() { return m_typeSize; };
  }
  void* createData() override { return new Decoded(); }
  void deleteData(void* data) override { delete static_cast<Decoded*>(data); }
  bool getKey(void*, InstanceHandle_t*, bool) override { return false; }

 private:
  Decoder decode_;
};

class Printer : public DataReaderListener {
 public:
  Printer(std::string topic, std::string type) : topic_(std::move(topic)), type_(std::move(type)) {}
  void on_data_available(DataReader* reader) override {
    Decoded value;
    SampleInfo info;
    while (reader->take_next_sample(&value, &info) == ReturnCode_t::RETCODE_OK) {
      if (!info.valid_data) continue;
      std::lock_guard<std::mutex> lock(out_mutex);
      std::cout << "{\"t\": " << std::fixed << now_s() << ", \"topic\": " << json_text(topic_)
                << ", \"type\": " << json_text(type_) << ", \"value\": " << value.value
                << ", \"encapsulation\": " << value.encapsulation << "}"
                << std::endl;
    }
  }
  void on_subscription_matched(DataReader*, const SubscriptionMatchedStatus& status) override {
    std::lock_guard<std::mutex> lock(out_mutex);
    std::cout << "{\"t\": " << std::fixed << now_s() << ", \"topic\": " << json_text(topic_)
              << ", \"matched\": " << status.current_count << "}" << std::endl;
  }

 private:
  std::string topic_, type_;
};

static bool type_for(const std::string& ros, std::string& dds, Decoder& decode) {
  if (ros == "std_msgs/msg/String") { dds = "std_msgs::msg::dds_::String_"; decode = read_string; }
  else if (ros == "std_msgs/msg/Int16") { dds = "std_msgs::msg::dds_::Int16_"; decode = read_int16; }
  else if (ros == "std_msgs/msg/Float64") { dds = "std_msgs::msg::dds_::Float64_"; decode = read_float64; }
  else if (ros == "std_msgs/msg/Header") { dds = "std_msgs::msg::dds_::Header_"; decode = read_header; }
  else return false;
  return true;
}

int main(int argc, char** argv) {
  if (argc < 3) {
    std::cerr << "usage: fastdds_listener DOMAIN TOPIC=TYPE..." << std::endl;
    return 2;
  }
  int first_topic = 2;
  std::string address = "127.0.0.1";
  if (argc > first_topic && std::string(argv[first_topic]).find('=') == std::string::npos) {
    address = argv[first_topic++];
  }
  std::string peer_address = address;
  if (argc > first_topic && std::string(argv[first_topic]).find('=') == std::string::npos) {
    peer_address = argv[first_topic++];
  }
  DomainParticipantQos pqos;
  pqos.name("fencekit_test_listener");
  pqos.transport().use_builtin_transports = false;
  auto udp = std::make_shared<eprosima::fastdds::rtps::UDPv4TransportDescriptor>();
  udp->interfaceWhiteList.push_back(address);
  pqos.transport().user_transports.push_back(udp);
  eprosima::fastrtps::rtps::Locator_t peer;
  eprosima::fastrtps::rtps::IPLocator::setIPv4(peer, peer_address);
  pqos.wire_protocol().builtin.initialPeersList.push_back(peer);

  DomainParticipant* participant =
      DomainParticipantFactory::get_instance()->create_participant(std::stoi(argv[1]), pqos);
  if (participant == nullptr) {
    std::cerr << "could not create the participant" << std::endl;
    return 1;
  }
  Subscriber* subscriber = participant->create_subscriber(SUBSCRIBER_QOS_DEFAULT);

  std::vector<std::unique_ptr<Printer>> printers;
  for (int i = first_topic; i < argc; ++i) {
    std::string arg = argv[i];
    auto eq = arg.find('=');
    std::string topic = arg.substr(0, eq), ros = arg.substr(eq + 1), dds;
    Decoder decode;
    if (eq == std::string::npos || !type_for(ros, dds, decode)) {
      std::cerr << "unknown TOPIC=TYPE: " << arg << std::endl;
      return 2;
    }
    TypeSupport type(new RosType(dds, decode));
    if (participant->find_type(dds) == nullptr) type.register_type(participant);
    Topic* t = participant->create_topic(topic, dds, TOPIC_QOS_DEFAULT);
    // ROS 2's default subscription profile: reliable, volatile, keep last 10.
    DataReaderQos rqos = DATAREADER_QOS_DEFAULT;
    rqos.reliability().kind = RELIABLE_RELIABILITY_QOS;
    rqos.durability().kind = VOLATILE_DURABILITY_QOS;
    rqos.history().kind = KEEP_LAST_HISTORY_QOS;
    rqos.history().depth = 10;
    printers.emplace_back(new Printer(topic, ros));
    subscriber->create_datareader(t, rqos, printers.back().get());
  }
  {
    std::lock_guard<std::mutex> lock(out_mutex);
    std::cout << "{\"t\": " << std::fixed << now_s() << ", \"ready\": true}" << std::endl;
  }
  std::string line;
  while (std::getline(std::cin, line)) {
  }
  participant->delete_contained_entities();
  DomainParticipantFactory::get_instance()->delete_participant(participant);
  return 0;
}
